"""The Hungarian pose loss's symmetric term (SLoss), two ways, side by side on this CPU.

SLoss needs, for every predicted model point, the nearest ground-truth point: a ``(M_s, P, P)``
distance matrix per decoder layer for the ``M_s`` matched symmetric instances (``P = 500`` model
points by default). ``autograd cdist`` differentiates ``torch.cdist(pred, gt).amin(-1)``, so
autograd keeps that matrix and its backward walks all of it; ``nearest under no_grad`` (what
``HungarianPoseLoss`` does) finds each nearest point without autograd and differentiates only the
``P`` chosen distances, the same value and gradient. Timed, alternating in each round:

* the loss alone, forward + backward, on random predictions against the embedded benchmark's
  real targets (batch ``--batch-sizes``, two decoder layers as the benchmark's model has);
* one whole training step of ``model_b`` at ``posehead.BENCHMARK`` (forward, loss, backward,
  AdamW step) on a real batch.

::

    python -m benchmarks.loss_cpu
    python -m benchmarks.loss_cpu --batch-sizes 8 16 64 --steps 5 --rounds 3

The table is headed by the CPU model and load. Before timing, the two nearest-point distances and their
gradients are compared in float64, and the whole loss and its gradients in float32; the run
stops if they differ.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
from collections.abc import Iterator

import torch
from torch import Tensor

from attnops.timing import environment
from posehead import BENCHMARK, build_model
from posehead.data import BOPDataset, collate, ensure_default_dataset
from posehead.geometry import rot6d_to_matrix
from posehead.losses import HungarianPoseLoss
from posehead.recipe import build_criterion

from .common import interleaved_medians


def _cdist_amin(pred: Tensor, gt: Tensor) -> Tensor:
    return torch.cdist(pred, gt).amin(-1)


@contextlib.contextmanager
def variant(name: str) -> Iterator[None]:
    """``HungarianPoseLoss`` with its nearest-point distance swapped for the named variant."""
    current = HungarianPoseLoss.__dict__["_nearest_point_distance"]
    if name == "autograd cdist":
        HungarianPoseLoss._nearest_point_distance = staticmethod(_cdist_amin)  # type: ignore[method-assign]
    try:
        yield
    finally:
        HungarianPoseLoss._nearest_point_distance = current  # type: ignore[method-assign]


VARIANTS = ("autograd cdist", "nearest under no_grad")


def random_outputs(B: int, N: int, C: int, layers: int, gen: torch.Generator) -> tuple[dict, list[Tensor]]:
    """Model-shaped predictions (the last layer and ``layers − 1`` auxiliary ones) and their leaves."""
    leaves: list[Tensor] = []

    def one() -> dict:
        raw = {
            "pred_logits": torch.randn(B, N, C + 1, generator=gen),
            "pred_boxes": torch.rand(B, N, 4, generator=gen) * 0.5 + 0.25,
            "pred_keypoints": torch.rand(B, N, 32, 2, generator=gen),
            "rot6d": torch.randn(B, N, 6, generator=gen),
            "pred_translation": torch.randn(B, N, 3, generator=gen) * 0.1 + torch.tensor([0.0, 0.0, 1.0]),
        }
        for v in raw.values():
            v.requires_grad_()
            leaves.append(v)
        out = {k: v for k, v in raw.items() if k != "rot6d"}
        out["pred_rotation"] = rot6d_to_matrix(raw["rot6d"])
        return out

    last = one()
    last["aux_outputs"] = [one() for _ in range(layers - 1)]
    return last, leaves


def check_equal(criterion, targets, N: int, C: int, layers: int) -> tuple[float, float]:
    """Worst |difference| between the variants: (the nearest-point distances and their gradient in
    float64, the cdist minimum taken through the same ``sqrt(d² + 1e-12)`` that keeps the
    gradient finite at d = 0; the whole loss and its gradients in float32, relative). Raises if
    they differ."""
    gen = torch.Generator().manual_seed(0)
    pred = torch.randn(6, 500, 3, generator=gen, dtype=torch.float64) * 0.05
    gt = torch.randn(6, 500, 3, generator=gen, dtype=torch.float64) * 0.05
    fns = (lambda p, g: (_cdist_amin(p, g).square() + 1e-12).sqrt(), HungarianPoseLoss._nearest_point_distance)
    res = []
    for fn in fns:
        x = pred.clone().requires_grad_()
        d = fn(x, gt)
        res.append((d.detach(), torch.autograd.grad(d.sum(), x)[0]))
    worst64 = max(float((a - b).abs().max()) for a, b in zip(*res))
    results = []
    for name in VARIANTS:
        outputs, leaves = random_outputs(len(targets), N, C, layers, torch.Generator().manual_seed(1))
        with variant(name):
            loss = criterion(outputs, targets)["loss"]
        grads = torch.autograd.grad(loss, leaves, allow_unused=True)
        results.append([loss.detach()] + [g if g is not None else torch.zeros_like(v) for g, v in zip(grads, leaves)])
    worst32 = max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-12)) for a, b in zip(*results))
    if worst64 > 1e-9 or worst32 > 1e-4:
        raise SystemExit(
            f"the variants differ: float64 distances {worst64:.3g}, float32 loss and gradients {worst32:.3g}"
        )
    return worst64, worst32


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 16, 64])
    p.add_argument("--steps", type=int, default=5, help="timed calls per variant and round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    if min(args.batch_sizes) <= 0 or args.steps <= 0 or args.rounds <= 0 or args.threads <= 0:
        p.error("--batch-sizes, --steps, --rounds and --threads must be positive")
    torch.set_num_threads(args.threads)
    root = ensure_default_dataset()
    data = BOPDataset(root, "train_synt", image_size=BENCHMARK["image_size"], skip_empty=True)
    if max(args.batch_sizes) > len(data):
        p.error(f"the largest batch size must be at most the {len(data)} training images")
    criterion = build_criterion(data.objects)  # 500 model points, as training
    C, N, layers = len(data.objects.names), BENCHMARK["num_objects"], BENCHMARK["decoder_layers"]
    env = environment("cpu")
    print(
        f"CPU {env['device_name']}, {env['cpu_count']} cores, load {env.get('load_average_1min')}, "
        f"torch {env['torch']}, {args.threads} torch thread(s); median of {args.rounds} rounds of {args.steps} calls"
    )

    _, _, targets = collate([data[i] for i in range(8)])
    w64, w32 = check_equal(criterion, targets, N, C, layers)
    print(
        f"equal before timing: nearest-point distances and gradient {w64:.1e} (float64), "
        f"loss and gradients {w32:.1e} relative (float32, batch 8)"
    )

    rows = []
    for B in args.batch_sizes:
        _, _, targets = collate([data[i] for i in range(B)])
        gen = torch.Generator().manual_seed(B)

        def loss_step(B=B, targets=targets, gen=gen) -> None:
            outputs, _ = random_outputs(B, N, C, layers, gen)
            criterion(outputs, targets)["loss"].backward()

        rows.append((f"loss forward + backward, batch {B}", loss_step))
    model = build_model("model_b", **BENCHMARK)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-5)
    for B in args.batch_sizes:
        images, K, targets = collate([data[i] for i in range(B)])

        def train_step(images=images, K=K, targets=targets) -> None:
            optimizer.zero_grad(set_to_none=True)
            criterion(model(images, K), targets)["loss"].backward()
            optimizer.step()

        rows.append((f"model_b training step, batch {B}", train_step))

    print(f"\n| ms a call | {' | '.join(VARIANTS)} | ratio |\n|---|---:|---:|---:|")
    for label, fn in rows:

        def steps(name: str, fn=fn) -> None:
            with variant(name):
                for _ in range(args.steps):
                    fn()

        medians = interleaved_medians({name: functools.partial(steps, name) for name in VARIANTS}, args.rounds)
        a, b = (medians[v] / args.steps * 1e3 for v in VARIANTS)
        print(f"| {label} | {a:.1f} | {b:.1f} | {a / b:.2f}× |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
