"""Test tolerances ``{dtype: (atol, rtol)}`` shared by implementations of the same kind.

An implementation declares its tolerances beside itself (``Implementation.tolerances``);
these are the two tables the dense-attention families have in common.
"""

import torch

#: A reference checked against itself or an exact brute-force definition.
REFERENCE_TOLERANCES = {
    torch.float64: (1e-12, 1e-10),
    torch.float32: (1e-6, 1e-5),
    torch.float16: (1e-3, 1e-3),
    torch.bfloat16: (1e-2, 1e-2),
}

#: ``F.scaled_dot_product_attention`` against the explicit-softmax reference: the fused
#: kernels accumulate in fp32 in another order, and in fp16/bf16 the reference rounds every
#: intermediate, so a few units of the last place are allowed there.
SDPA_TOLERANCES = {
    torch.float64: (1e-10, 1e-8),
    torch.float32: (1e-5, 1e-4),
    torch.float16: (5e-3, 1e-2),
    torch.bfloat16: (3e-2, 5e-2),
}
