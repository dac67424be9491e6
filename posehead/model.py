"""The pose model: patch embedding → encoder → decoder with object queries → aggregation → heads.

``PoseHeadModel`` only wires injected parts together (DETR style); :func:`build_from_config`
builds the parts from a :class:`PoseHeadConfig`, and ``posehead.build_model(preset, **overrides)``
starts from a preset (``posehead.presets``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import attnops
import torch
from torch import Tensor, nn

from .encoders import (
    DeformableEncoder,
    EarlyFusionEncoder,
    EncoderMemory,
    GlobalEncoder,
    PatchEmbedding,
    SwinEncoder,
    feed_forward,
)
from .heads import PoseHeads, QueryAggregation

__all__ = ["DecoderLayer", "PoseDecoder", "PoseHeadConfig", "PoseHeadModel", "build_from_config"]

ENCODERS = ("global", "shifted_window", "deformable", "early_fusion")
CROSS_ATTENTIONS = ("global", "deformable")

# ImageNet statistics: the model takes images in [0, 1] and normalises them itself.
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class PoseHeadConfig:
    """Everything that defines a model. Operators are named as in the attnops registry.

    Attributes:
        encoder: ``"global"`` | ``"shifted_window"`` | ``"deformable"`` | ``"early_fusion"``.
        decoder_cross_attention: ``"global"`` | ``"deformable"``.
        num_classes: object classes ``C`` (21 for YCB-V); logits have ``C + 1``.
        num_objects: ``N``, objects predicted per image.
        aggregation: ``m``; the decoder runs ``N·m`` queries, concatenated ``m`` at a time.
        refine: per-layer heads, later layers predicting a Δ (see ``posehead.heads``).
        d_model, n_heads, ffn_dim: transformer width, heads, FFN hidden width.
        encoder_layers, decoder_layers: depths. For ``"shifted_window"`` the four Swin stages
            get depths ``swin_depths`` or, if None, ``(2, 2, encoder_layers, 2)`` capped at
            ``encoder_layers`` (Swin-T's ``(2, 2, 6, 2)`` for 6).
        dropout: in the transformer layers.
        strides: patch strides of the token levels. For ``"shifted_window"``: the stride of
            the first Swin stage; the stages are at ``s, 2s, 4s, 8s``.
        stem_channels: channels of the optional stride-4 conv stem (0: patches from pixels).
        image_size: nominal ``(H, W)`` (examples, FLOP counts); any size runs.
        n_points: sampling points per head and level of deformable attention (4; 16 an option).
        window_size: Swin window; for ``"early_fusion"`` None means global patch attention.
        swin_dims: widths of the 4 Swin stages; None: ``(d/2, d, d, d)``.
        swin_depths: see ``encoder_layers``.
        memory_stages: Swin stages the decoder attends to (default the stride-8/16/32 ones).
        impl: attnops implementation: one name for every operator (``"auto"``,
            ``"reference"``, ...), or a mapping ``{family: name}`` (e.g.
            ``{"deformable": "torch"}``), families not named using ``"auto"``. The early-fusion
            blocks use the ``"early_fusion"`` entry for their patch attention too.
        normalize_input: the model normalises ``[0, 1]`` images with ImageNet mean/std.
    """

    encoder: str = "global"
    decoder_cross_attention: str = "global"
    num_classes: int = 21
    num_objects: int = 20
    aggregation: int = 1
    refine: bool = False
    d_model: int = 256
    n_heads: int = 8
    ffn_dim: int = 1024
    encoder_layers: int = 6
    decoder_layers: int = 6
    dropout: float = 0.1
    strides: tuple[int, ...] = (16,)
    stem_channels: int = 32
    image_size: tuple[int, int] = (480, 640)
    n_points: int = 4
    window_size: int | None = 7
    swin_dims: tuple[int, ...] | None = None
    swin_depths: tuple[int, ...] | None = None
    memory_stages: tuple[int, ...] = (1, 2, 3)
    impl: str | Mapping[str, str] = "auto"
    normalize_input: bool = True

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be a positive int, got {v!r}")

        for name in ("num_classes", "num_objects", "aggregation", "d_model", "n_heads", "ffn_dim", "decoder_layers", "n_points"):
            positive(name)
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS} (attnops operator names), got {self.encoder!r}")
        if self.decoder_cross_attention not in CROSS_ATTENTIONS:
            raise ValueError(f"decoder_cross_attention must be one of {CROSS_ATTENTIONS}, got {self.decoder_cross_attention!r}")
        for op in {self.encoder, self.decoder_cross_attention}:
            attnops.get(op)  # an operator missing from the registry fails here, by name
        if self.encoder_layers < 0 or (self.encoder_layers == 0 and self.encoder in ("shifted_window", "early_fusion")):
            raise ValueError(f"encoder_layers must be >= 1 for {self.encoder!r} (>= 0 otherwise), got {self.encoder_layers}")
        if self.d_model % self.n_heads or self.d_model % 4:
            raise ValueError(f"d_model must be divisible by n_heads={self.n_heads} and by 4, got {self.d_model}")
        self._check_impl()
        object.__setattr__(self, "strides", tuple(self.strides))
        object.__setattr__(self, "image_size", tuple(self.image_size))
        if not self.strides or any(isinstance(s, bool) or not isinstance(s, int) or s <= 0 for s in self.strides):
            raise ValueError(f"strides must be a non-empty tuple of positive ints, got {self.strides!r}")
        if self.stem_channels < 0:
            raise ValueError(f"stem_channels must be >= 0, got {self.stem_channels}")
        if self.stem_channels and any(s % 4 for s in self.strides):
            raise ValueError(f"with a conv stem (stem_channels > 0) strides must be multiples of 4, got {self.strides}")
        if self.encoder == "shifted_window":
            if len(self.strides) != 1:
                raise ValueError(f"the shifted_window encoder takes one stride (its first stage), got {self.strides}")
            if not isinstance(self.window_size, int) or self.window_size <= 0:
                raise ValueError(f"the shifted_window encoder needs an int window_size, got {self.window_size!r}")
            n_stages = len(self.swin_dims_resolved)
            if len(self.swin_depths_resolved) != n_stages:
                raise ValueError(f"swin_depths must have {n_stages} entries (one per stage), got {self.swin_depths}")
            bad = [i for i in self.memory_stages if not 0 <= i < n_stages]
            if bad or not self.memory_stages:
                raise ValueError(f"memory_stages must be stage indices in [0, {n_stages}), got {self.memory_stages}")
        if self.encoder == "early_fusion" and len(self.strides) != 1:
            raise ValueError(f"the early_fusion encoder takes one stride, got {self.strides}")
        if self.encoder == "early_fusion" and self.window_size is not None and self.window_size <= 0:
            raise ValueError(f"window_size must be a positive int or None, got {self.window_size!r}")

    def _check_impl(self) -> None:
        if isinstance(self.impl, str):
            return
        if not isinstance(self.impl, Mapping):
            raise ValueError(f"impl must be an implementation name or a mapping {{family: name}}, got {self.impl!r}")
        known = attnops.list_operators()
        unknown = sorted(k for k in self.impl if k not in known)
        if unknown:
            raise ValueError(f"impl names unknown operator families {unknown}; known: {', '.join(known)}")
        bad = {k: v for k, v in self.impl.items() if not isinstance(v, str)}
        if bad:
            raise ValueError(f"impl values must be implementation names (str), got {bad}")
        object.__setattr__(self, "impl", dict(self.impl))  # a private copy

    def impl_for(self, family: str) -> str:
        """The implementation name used for the operator ``family``."""
        return self.impl if isinstance(self.impl, str) else self.impl.get(family, "auto")

    # derived sizes
    @property
    def num_queries(self) -> int:
        """Decoder queries ``N·m``."""
        return self.num_objects * self.aggregation

    @property
    def swin_dims_resolved(self) -> tuple[int, ...]:
        d = self.d_model
        return tuple(self.swin_dims) if self.swin_dims is not None else (d // 2, d, d, d)

    @property
    def swin_depths_resolved(self) -> tuple[int, ...]:
        if self.swin_depths is not None:
            return tuple(self.swin_depths)
        L = self.encoder_layers
        return (min(2, L), min(2, L), L, min(2, L))

    @property
    def n_levels(self) -> int:
        """Token levels the decoder's memory has."""
        return len(self.memory_stages) if self.encoder == "shifted_window" else len(self.strides)

    @property
    def memory_strides(self) -> tuple[int, ...]:
        if self.encoder == "shifted_window":
            return tuple(self.strides[0] * 2**i for i in self.memory_stages)
        return self.strides


# --------------------------------------------------------------------------- decoder


class DecoderLayer(nn.Module):
    """Post-norm DETR decoder layer: query self-attention, cross-attention, FFN.

    Cross-attention is global (keys = memory tokens + positions) or multi-scale deformable
    (Deformable DETR: sampling around each query's reference point on every level).
    """

    def __init__(
        self, d: int, n_heads: int, ffn_dim: int, dropout: float, cross: str, n_levels: int, n_points: int,
        self_attn_impl: str = "auto", cross_attn_impl: str = "auto",
    ) -> None:
        super().__init__()
        self.cross = cross
        self.self_attn = attnops.GlobalAttention(d, n_heads, impl=self_attn_impl)
        if cross == "deformable":
            self.cross_attn: nn.Module = attnops.MSDeformAttn(d, n_levels, n_heads, n_points, impl=cross_attn_impl)
        else:
            self.cross_attn = attnops.GlobalAttention(d, n_heads, impl=cross_attn_impl)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = feed_forward(d, ffn_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, tgt: Tensor, query_pos: Tensor, reference_points: Tensor | None, memory: EncoderMemory) -> Tensor:
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.dropout(self.self_attn(q, q, tgt)))
        if self.cross == "deformable":
            attn = self.cross_attn(
                tgt + query_pos, reference_points, memory.tokens, list(memory.shapes), memory.level_start_index, memory.padding_mask
            )
        else:
            attn = self.cross_attn(tgt + query_pos, memory.tokens + memory.pos, memory.tokens, key_padding_mask=memory.padding_mask)
        tgt = self.norm2(tgt + self.dropout(attn))
        return self.norm3(tgt + self.dropout(self.ffn(tgt)))


class PoseDecoder(nn.Module):
    """A stack of :class:`DecoderLayer`; returns every layer's output for the per-layer heads.

    For deformable cross-attention each query's reference point is ``sigmoid(Linear(query_pos))``
    (Deformable DETR, single stage), shared by all levels and layers.
    """

    def __init__(
        self, d: int, n_heads: int, ffn_dim: int, num_layers: int, dropout: float, cross: str, n_levels: int, n_points: int,
        self_attn_impl: str = "auto", cross_attn_impl: str = "auto",
    ) -> None:
        super().__init__()
        self.n_levels = n_levels
        self.layers = nn.ModuleList(
            DecoderLayer(d, n_heads, ffn_dim, dropout, cross, n_levels, n_points, self_attn_impl, cross_attn_impl)
            for _ in range(num_layers)
        )
        self.reference_points = nn.Linear(d, 2) if cross == "deformable" else None
        if self.reference_points is not None:
            nn.init.xavier_uniform_(self.reference_points.weight)
            nn.init.zeros_(self.reference_points.bias)

    def initial_reference_points(self, query_pos: Tensor) -> Tensor | None:
        """``query_pos (B, Nq, d)`` → each query's reference point ``(B, Nq, 2)`` in [0, 1] as
        (x, y); None without deformable cross-attention."""
        return None if self.reference_points is None else self.reference_points(query_pos).sigmoid()

    def forward(
        self, tgt: Tensor, query_pos: Tensor, memory: EncoderMemory, reference_points: Tensor | None = None
    ) -> Tensor:
        """``tgt``, ``query_pos`` ``(B, Nq, d)`` → ``(num_layers, B, Nq, d)``.

        ``reference_points`` ``(B, Nq, 2)``: as :meth:`initial_reference_points` (computed here
        when not given; pass them in to reuse them, e.g. as the heads' anchors)."""
        ref = reference_points
        if ref is None:
            ref = self.initial_reference_points(query_pos)
        per_level = None if ref is None else ref[:, :, None, :].expand(-1, -1, self.n_levels, -1)
        outputs = []
        for layer in self.layers:
            tgt = layer(tgt, query_pos, per_level, memory)
            outputs.append(tgt)
        return torch.stack(outputs)


# --------------------------------------------------------------------------- model


class PoseHeadModel(nn.Module):
    """Multi-object 6D pose model (YOLOPose-like set prediction).

    Args:
        config: the :class:`PoseHeadConfig` it was built from (kept for reference).
        patch_embed: image → token levels (:class:`posehead.encoders.PatchEmbedding`).
        encoder: levels (+ queries) → memory (+ queries); see ``posehead.encoders``.
        decoder: ``(tgt, query_pos, memory)`` → ``(layers, B, N·m, d)``.
        aggregation: :class:`posehead.heads.QueryAggregation`.
        heads: :class:`posehead.heads.PoseHeads`.
    """

    def __init__(
        self,
        config: PoseHeadConfig,
        patch_embed: nn.Module,
        encoder: nn.Module,
        decoder: PoseDecoder,
        aggregation: QueryAggregation,
        heads: PoseHeads,
    ) -> None:
        super().__init__()
        self.config = config
        self.patch_embed, self.encoder, self.decoder = patch_embed, encoder, decoder
        self.aggregation, self.heads = aggregation, heads
        d, nq = config.d_model, config.num_queries
        self.query_embed = nn.Embedding(nq, d)  # content of the object queries
        self.query_pos = nn.Embedding(nq, d)  # their positional part
        nn.init.normal_(self.query_embed.weight, std=0.02)
        self.register_buffer("pixel_mean", torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor, K: Tensor) -> dict[str, object]:
        """Predict ``N`` objects per image.

        Args:
            images: ``(B, 3, H, W)`` float, RGB in ``[0, 1]`` (normalised inside unless
                ``config.normalize_input`` is False); any ``H, W``.
            K: ``(B, 3, 3)`` camera intrinsics of these images (in their pixel units).

        Returns:
            ``pred_logits (B, N, C+1)`` (last = no object), ``pred_boxes (B, N, 4)`` normalised
            cxcywh, ``pred_keypoints (B, N, 32, 2)`` normalised by ``(W, H)``,
            ``pred_rotation (B, N, 3, 3)``, ``pred_translation (B, N, 3)`` metres, and
            ``aux_outputs``: a list of ``decoder_layers − 1`` such dicts (without
            ``aux_outputs``) for the earlier decoder layers, first layer first.
        """
        if not isinstance(images, Tensor) or images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must have shape (B, 3, H, W), got {tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__}")
        if not images.is_floating_point():
            raise ValueError(f"images must be floating point in [0, 1], got {images.dtype}")
        B, _, H, W = images.shape
        if not isinstance(K, Tensor) or tuple(K.shape) != (B, 3, 3):
            raise ValueError(f"K must have shape (B, 3, 3) = ({B}, 3, 3), got {tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__}")
        x = (images - self.pixel_mean.to(images)) / self.pixel_std.to(images) if self.config.normalize_input else images

        levels, pad_masks = self.patch_embed(x)
        tgt = self.query_embed.weight[None].expand(B, -1, -1).to(levels[0].dtype)
        query_pos = self.query_pos.weight[None].expand(B, -1, -1).to(levels[0].dtype)
        memory, tgt = self.encoder(levels, pad_masks, tgt, query_pos)
        ref = self.decoder.initial_reference_points(query_pos)  # [B, N*m, 2] or None
        hs = self.decoder(tgt, query_pos, memory, ref)  # [layers, B, N*m, d]
        objects = self.aggregation(hs)  # [layers, B, N, m*d]
        anchors = None
        if ref is not None:  # an object's anchor: the mean reference point of its m queries
            anchors = ref.unflatten(1, (-1, self.config.aggregation)).mean(2)  # [B, N, 2]
        outs = self.heads(list(objects.unbind(0)), (H, W), K, anchors)
        result: dict[str, object] = dict(outs[-1])
        result["aux_outputs"] = outs[:-1]
        return result


    def example_inputs(self, batch_size: int = 1, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
        """Random ``images (B, 3, H, W)`` at ``config.image_size`` and YCB-V's camera ``K (B, 3, 3)``
        scaled to that size: inputs for FLOP counts, timing and smoke tests."""
        H, W = self.config.image_size
        device = device if device is not None else self.pixel_mean.device
        sx, sy = W / 640, H / 480  # YCB-V's intrinsics are for 640×480
        K = torch.tensor([[1066.778 * sx, 0.0, 312.9869 * sx], [0.0, 1067.487 * sy, 241.3109 * sy], [0.0, 0.0, 1.0]])
        return torch.rand(batch_size, 3, H, W, device=device), K.to(device).expand(batch_size, 3, 3).clone()


def build_from_config(config: PoseHeadConfig) -> PoseHeadModel:
    """Build every part from ``config`` and wire them into a :class:`PoseHeadModel`."""
    c = config
    d = c.d_model
    if c.encoder == "shifted_window":
        dims, depths = c.swin_dims_resolved, c.swin_depths_resolved
        head_dim = d // c.n_heads
        heads = tuple(max(1, dim // head_dim) for dim in dims)
        patch_embed = PatchEmbedding(c.strides, dims[0], c.stem_channels, pad_multiple=c.strides[0] * 2 ** (len(dims) - 1))
        encoder: nn.Module = SwinEncoder(
            dims[0], dims, depths, heads, d, c.memory_stages, c.window_size, c.impl_for("shifted_window")  # type: ignore[arg-type]
        )
    else:
        patch_embed = PatchEmbedding(c.strides, d, c.stem_channels)
        if c.encoder == "global":
            encoder = GlobalEncoder(d, c.n_heads, c.ffn_dim, c.encoder_layers, len(c.strides), c.dropout, c.impl_for("global"))
        elif c.encoder == "deformable":
            encoder = DeformableEncoder(
                d, c.n_heads, c.ffn_dim, c.encoder_layers, len(c.strides), c.n_points, c.dropout, c.impl_for("deformable")
            )
        else:
            encoder = EarlyFusionEncoder(d, c.n_heads, c.encoder_layers, c.ffn_dim / d, c.window_size, c.impl_for("early_fusion"))
    decoder = PoseDecoder(
        d, c.n_heads, c.ffn_dim, c.decoder_layers, c.dropout, c.decoder_cross_attention, c.n_levels, c.n_points,
        self_attn_impl=c.impl_for("global"), cross_attn_impl=c.impl_for(c.decoder_cross_attention),
    )
    anchored = c.decoder_cross_attention == "deformable"  # predictions relative to reference points
    heads_ = PoseHeads(c.decoder_layers, d * c.aggregation, d, c.num_classes, c.refine, anchored=anchored)
    return PoseHeadModel(c, patch_embed, encoder, decoder, QueryAggregation(c.aggregation), heads_)
