"""``PoseHeadConfig``: everything that defines a pose model, validated once at construction.

Each field has one owner here; the builders (``posehead.models.model.build_from_config``, the
encoder builders of ``posehead.models.encoders``) only read it. Valid encoder names are the
registered encoders, valid cross-attentions the decoder's.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping

import attnops

from .decoder import CROSS_ATTENTIONS
from .encoders import list_encoders

__all__ = ["PoseHeadConfig"]


@dataclasses.dataclass(frozen=True)
class PoseHeadConfig:
    """Everything that defines a model. Operators are named as in the attnops registry.

    Attributes:
        encoder: ``"global"`` | ``"shifted_window"`` | ``"deformable"`` | ``"early_fusion"``.
        decoder_cross_attention: ``"global"`` | ``"deformable"``.
        num_classes: object classes ``C`` (21 for YCB-V); logits have ``C + 1``.
        num_objects: ``N``, objects predicted per image.
        aggregation: ``m``; the decoder runs ``N·m`` queries, concatenated ``m`` at a time.
        refine: per-layer heads, later layers predicting a Δ (see ``posehead.models.heads``).
        d_model, n_heads, ffn_dim: transformer width, heads, FFN hidden width.
        encoder_layers, decoder_layers: depths. For ``"shifted_window"`` the four Swin stages
            get depths ``swin_depths`` or, if None, ``(2, 2, encoder_layers, 2)`` capped at
            ``encoder_layers`` (Swin-T's ``(2, 2, 6, 2)`` for 6).
        dropout: in the transformer layers.
        strides: patch strides of the token levels. For ``"shifted_window"``: the stride of
            the first Swin stage; the stages are at ``s, 2s, 4s, 8s``.
        stem_channels: channels of the optional stride-4 conv stem (0: patches from pixels).
        stem_blocks: residual 3×3 blocks after the stem, at stride 4 (``StemBlock``; 0: none).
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
        box_readout: ``k > 0`` adds the encoder's first-level features at a ``k×k`` grid in
            each predicted box to the embedding the keypoint, rotation and translation heads
            read (``posehead.models.box_readout``); 0 (the paper's model): no readout.
        box_readout_source: what the readout samples: ``"memory"`` (the encoder's first level)
            or ``"image"`` (the normalised pixels, through a small crop CNN; ``k`` a multiple
            of 4).
        readout_class: the class head reads the box readout too: each layer's class logits come
            from its embedding plus the readout of its predicted box, as its keypoints, rotation
            and translation do (needs ``box_readout``); False: from the embedding alone.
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
    stem_blocks: int = 0
    image_size: tuple[int, int] = (480, 640)
    n_points: int = 4
    window_size: int | None = 7
    swin_dims: tuple[int, ...] | None = None
    swin_depths: tuple[int, ...] | None = None
    memory_stages: tuple[int, ...] = (1, 2, 3)
    impl: str | Mapping[str, str] = "auto"
    normalize_input: bool = True
    box_readout: int = 0
    box_readout_source: str = "memory"
    readout_class: bool = False

    def __post_init__(self) -> None:
        # One small check per topic, in this order (the first problem found is reported).
        self._check_positive_ints()
        self._check_kinds()
        self._check_operators()
        self._check_encoder_layers()
        self._check_width()
        self._check_impl()
        self._check_strides()
        self._check_shifted_window()
        self._check_early_fusion()

    def _check_positive_ints(self) -> None:
        for name in (
            "num_classes",
            "num_objects",
            "aggregation",
            "d_model",
            "n_heads",
            "ffn_dim",
            "decoder_layers",
            "n_points",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be a positive int, got {v!r}")

    def _check_kinds(self) -> None:
        # what the builders read without checking: a str from the CLI's --set (a value that is not
        # JSON, e.g. refine=False) would be truthy, and a float fails deep inside a layer
        for name in ("refine", "normalize_input"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name, least in (("encoder_layers", None), ("stem_channels", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or (least is not None and v < least):
                raise ValueError(f"{name} must be an int{'' if least is None else f' >= {least}'}, got {v!r}")
        d = self.dropout
        if isinstance(d, bool) or not isinstance(d, numbers.Real) or not (0 <= d < 1):
            raise ValueError(f"dropout must be a number in [0, 1), got {d!r}")
        size = self.image_size
        if (
            isinstance(size, str)
            or not isinstance(size, (tuple, list))
            or len(size) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) or v <= 0 for v in size)
        ):
            raise ValueError(f"image_size must be (H, W), two positive ints, got {size!r}")

    def _check_operators(self) -> None:
        encoders = list_encoders()
        if self.encoder not in encoders:
            raise ValueError(f"encoder must be one of {encoders} (attnops operator names), got {self.encoder!r}")
        if self.decoder_cross_attention not in CROSS_ATTENTIONS:
            raise ValueError(
                f"decoder_cross_attention must be one of {CROSS_ATTENTIONS}, got {self.decoder_cross_attention!r}"
            )
        for op in {self.encoder, self.decoder_cross_attention}:
            attnops.get(op)  # an operator missing from the registry fails here, by name

    def _check_encoder_layers(self) -> None:
        if self.encoder_layers < 0 or (self.encoder_layers == 0 and self.encoder in ("shifted_window", "early_fusion")):
            raise ValueError(
                f"encoder_layers must be >= 1 for {self.encoder!r} (>= 0 otherwise), got {self.encoder_layers}"
            )

    def _check_width(self) -> None:
        if self.d_model % self.n_heads or self.d_model % 4:
            raise ValueError(f"d_model must be divisible by n_heads={self.n_heads} and by 4, got {self.d_model}")

    def _check_strides(self) -> None:
        object.__setattr__(self, "strides", tuple(self.strides))
        object.__setattr__(self, "image_size", tuple(self.image_size))
        if not self.strides or any(isinstance(s, bool) or not isinstance(s, int) or s <= 0 for s in self.strides):
            raise ValueError(f"strides must be a non-empty tuple of positive ints, got {self.strides!r}")
        if isinstance(self.box_readout, bool) or not isinstance(self.box_readout, int) or self.box_readout < 0:
            raise ValueError(f"box_readout must be an int >= 0 (0 = off), got {self.box_readout!r}")
        if self.box_readout_source not in ("memory", "image"):
            raise ValueError(f"box_readout_source must be 'memory' or 'image', got {self.box_readout_source!r}")
        if self.box_readout_source == "image" and self.box_readout % 4:
            raise ValueError(
                f"box_readout_source='image' reads a box_readout x box_readout crop through two stride-2 "
                f"convolutions: box_readout must be a multiple of 4, got {self.box_readout}"
            )
        if not isinstance(self.readout_class, bool):
            raise ValueError(f"readout_class must be True or False, got {self.readout_class!r}")
        if self.readout_class and not self.box_readout:
            raise ValueError("readout_class=True makes the class head read the box readout: it needs box_readout > 0")
        if isinstance(self.stem_blocks, bool) or not isinstance(self.stem_blocks, int) or self.stem_blocks < 0:
            raise ValueError(f"stem_blocks must be an int >= 0 (0 = none), got {self.stem_blocks!r}")
        if self.stem_blocks and not self.stem_channels:
            raise ValueError(f"stem_blocks needs a conv stem (stem_channels > 0), got stem_blocks={self.stem_blocks}")
        if self.stem_channels and any(s % 4 for s in self.strides):
            raise ValueError(f"with a conv stem (stem_channels > 0) strides must be multiples of 4, got {self.strides}")

    def _check_shifted_window(self) -> None:
        if self.encoder != "shifted_window":
            return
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

    def _check_early_fusion(self) -> None:
        if self.encoder != "early_fusion":
            return
        if len(self.strides) != 1:
            raise ValueError(f"the early_fusion encoder takes one stride, got {self.strides}")
        if self.window_size is not None and self.window_size <= 0:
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
        """Decoder queries ``N·m`` (the count ``QueryAggregation.num_queries`` gives the model)."""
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
