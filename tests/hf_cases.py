"""Tiny random-init transformers models, one per family with a deformable attention core.

Each builder returns ``(model, inputs)``: a model with widths of 8 to 32, one or two layers
and a random-init backbone from a tiny config (nothing is downloaded), and inputs for a batch
of two 64x64 images. The backbones follow transformers' own model tests (ResNet, Swin, HGNetV2,
ViT/DINOv2 configs); the parameters are then jittered (:func:`jitter`) so that no output is
blind to the attention core (D-FINE's gates start closed, sampling offsets start at zero).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import transformers as T

__all__ = ["BUILDERS", "SEEDS", "build", "jitter", "reset_caches"]

Case = tuple[torch.nn.Module, dict[str, torch.Tensor]]


def _images(batch: int = 2, side: int = 64) -> torch.Tensor:
    return torch.randn(batch, 3, side, side, generator=torch.Generator().manual_seed(0))


def _swin(out_features: tuple[str, ...] = ("stage2", "stage3", "stage4")) -> T.SwinConfig:
    return T.SwinConfig(
        window_size=4,
        embed_dim=8,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 1, 1],
        image_size=64,
        out_features=list(out_features),
    )


def _hgnet(out_features: tuple[str, ...] = ("stage2", "stage3", "stage4")) -> T.HGNetV2Config:
    return T.HGNetV2Config(
        stage_in_channels=[8, 16, 16, 16],
        stage_mid_channels=[8, 8, 8, 8],
        stage_out_channels=[16, 16, 16, 16],
        stage_num_blocks=[1, 1, 1, 1],
        stage_downsample=[False, True, True, True],
        stage_light_block=[False, False, True, True],
        stage_kernel_size=[3, 3, 5, 5],
        stage_numb_of_layers=[1, 1, 1, 1],
        embedding_size=8,
        hidden_sizes=[16, 16, 16, 16],
        depths=[1, 1, 1, 1],
        out_features=list(out_features),
        stem_channels=[3, 8, 8],
        use_lab=True,
    )


def _resnet(config_class: type = T.ResNetConfig) -> T.PretrainedConfig:
    return config_class(
        embedding_size=8,
        hidden_sizes=[8, 16, 16, 16],
        depths=[1, 1, 1, 1],
        out_features=["stage2", "stage3", "stage4"],
    )


#: the RT-DETR-style hybrid encoder and decoder shared by RT-DETR, its v2, D-FINE, DEIMv2, PP-DocLayout
_RT_DETR = dict(
    encoder_hidden_dim=16,
    encoder_in_channels=[16, 16, 16],
    encoder_ffn_dim=16,
    encoder_attention_heads=2,
    d_model=16,
    num_queries=5,
    decoder_in_channels=[16, 16, 16],
    decoder_ffn_dim=16,
    decoder_layers=2,
    decoder_attention_heads=2,
    decoder_n_points=2,
    num_denoising=0,
    num_labels=3,
)
#: DETR-style encoder-decoder (two decoder layers: transformers 5.27 cannot tie one layer's box head)
_DETR = dict(
    d_model=32,
    encoder_layers=1,
    decoder_layers=2,
    encoder_attention_heads=4,
    decoder_attention_heads=4,
    encoder_ffn_dim=16,
    decoder_ffn_dim=16,
    num_queries=5,
    num_feature_levels=4,
    encoder_n_points=2,
    decoder_n_points=2,
    dropout=0.0,
)
_BERT = dict(
    hidden_size=8,
    num_hidden_layers=1,
    num_attention_heads=2,
    intermediate_size=8,
    max_position_embeddings=16,
    model_type="bert",
)
_TOKENS = torch.tensor([[101, 3869, 1012, 11420, 1012, 102]] * 2)  # '[CLS] fish. shark. [SEP]'


def deformable_detr() -> Case:
    config = T.DeformableDetrConfig(
        backbone_config=_resnet(), use_timm_backbone=False, use_pretrained_backbone=False, num_labels=3, **_DETR
    )
    return T.DeformableDetrForObjectDetection(config), {"pixel_values": _images()}


def rt_detr() -> Case:
    config = T.RTDetrConfig(backbone_config=_resnet(T.RTDetrResNetConfig), **_RT_DETR)
    return T.RTDetrForObjectDetection(config), {"pixel_values": _images()}


def rt_detr_v2() -> Case:
    config = T.RTDetrV2Config(backbone_config=_resnet(T.RTDetrResNetConfig), **_RT_DETR)
    return T.RTDetrV2ForObjectDetection(config), {"pixel_values": _images()}


def grounding_dino() -> Case:
    config = T.GroundingDinoConfig(
        backbone_config=_swin(), use_timm_backbone=False, text_config=_BERT, max_text_len=7, **_DETR
    )
    return T.GroundingDinoForObjectDetection(config), {"pixel_values": _images(), "input_ids": _TOKENS}


def mm_grounding_dino() -> Case:
    config = T.MMGroundingDinoConfig(
        backbone_config=_swin(), use_timm_backbone=False, text_config=_BERT, max_text_len=7, **_DETR
    )
    return T.MMGroundingDinoForObjectDetection(config), {"pixel_values": _images(), "input_ids": _TOKENS}


def omdet_turbo() -> Case:
    text = dict(
        hidden_size=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=16,
        max_position_embeddings=8,
        model_type="clip_text_model",
    )
    backbone = dict(
        embed_dim=8,
        depths=(1, 1, 1, 1),
        num_heads=(1, 1, 1, 1),
        window_size=4,
        image_size=64,
        out_indices=(2, 3, 4),
        model_type="swin",
    )
    config = T.OmDetTurboConfig(
        text_config=text,
        backbone_config=backbone,
        use_timm_backbone=False,
        apply_layernorm_after_vision_backbone=False,
        image_size=64,
        encoder_in_channels=(16, 32, 64),
        encoder_layers=1,
        encoder_projection_indices=[2],
        encoder_attention_heads=2,
        encoder_dim_feedforward=16,
        encoder_hidden_dim=8,
        vision_features_channels=[8, 8, 8],
        decoder_num_layers=2,
        decoder_num_heads=2,
        decoder_num_points=2,
        decoder_hidden_dim=8,
        decoder_dim_feedforward=16,
        num_queries=5,
        num_feature_levels=3,
        task_encoder_hidden_dim=16,
        class_embed_dim=16,
        text_projection_in_dim=16,
        text_projection_out_dim=16,
    )
    batch, classes, length = 2, 3, 7
    g = torch.Generator().manual_seed(0)
    inputs = {
        "pixel_values": _images(batch),
        "classes_input_ids": torch.randint(0, 10, (batch * classes, length), generator=g),
        "classes_attention_mask": torch.ones(batch * classes, length, dtype=torch.long),
        "tasks_input_ids": torch.randint(0, 10, (batch, length), generator=g),
        "tasks_attention_mask": torch.ones(batch, length, dtype=torch.long),
        "classes_structure": torch.full((batch,), classes, dtype=torch.long),
    }
    return T.OmDetTurboForObjectDetection(config), inputs


def lw_detr() -> Case:
    backbone = T.LwDetrViTConfig(
        hidden_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        window_block_indices=[0],
        out_indices=[1, 2],
        num_windows=4,
        image_size=64,
        patch_size=16,
    )
    config = T.LwDetrConfig(
        backbone_config=backbone,
        d_model=32,
        projector_scale_factors=[2.0, 0.5],
        decoder_ffn_dim=16,
        decoder_layers=2,
        decoder_self_attention_heads=2,
        decoder_cross_attention_heads=2,
        decoder_n_points=2,
        num_queries=5,
        group_detr=1,
        num_labels=3,
    )
    return T.LwDetrForObjectDetection(config), {"pixel_values": _images()}


def rf_detr() -> Case:
    backbone = T.RfDetrDinov2Config(
        hidden_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        mlp_ratio=2,
        out_features=["stage1", "stage2"],
        patch_size=16,
        num_windows=2,
        image_size=64,
    )
    config = T.RfDetrConfig(
        backbone_config=backbone,
        d_model=32,
        decoder_ffn_dim=16,
        decoder_layers=2,
        decoder_self_attention_heads=2,
        decoder_cross_attention_heads=2,
        decoder_n_points=2,
        num_queries=5,
        group_detr=1,
        num_labels=3,
        dropout=0.0,
    )
    return T.RfDetrForObjectDetection(config), {"pixel_values": _images()}


def pp_doclayout_v2() -> Case:
    reading_order = dict(
        hidden_size=16,
        num_attention_heads=2,
        intermediate_size=16,
        num_hidden_layers=1,
        coordinate_size=8,
        shape_size=8,
        global_pointer_head_size=8,
    )
    config = T.PPDocLayoutV2Config(
        backbone_config=_hgnet(),
        reading_order_config=reading_order,
        class_thresholds=[0.5] * 3,
        class_order=[0, 1, 2],
        **_RT_DETR,
    )
    return T.PPDocLayoutV2ForObjectDetection(config), {"pixel_values": _images()}


def pp_doclayout_v3() -> Case:
    config = T.PPDocLayoutV3Config(
        backbone_config=_hgnet(("stage1", "stage2", "stage3", "stage4")),
        x4_feat_dim=16,
        mask_feature_channels=[16, 16],
        num_prototypes=4,
        # random masks are empty: mask-enhanced reference boxes would all sit at (0, 0) with no size
        mask_enhanced=False,
        global_pointer_head_size=8,
        **_RT_DETR,
    )
    return T.PPDocLayoutV3ForObjectDetection(config), {"pixel_values": _images()}


def pp_doclayout_v4() -> Case:
    config = T.PPDocLayoutV4Config(backbone_config=_hgnet(), global_pointer_head_size=8, hidden_size=16, **_RT_DETR)
    return T.PPDocLayoutV4ForObjectDetection(config), {"pixel_values": _images()}


def mask2former() -> Case:
    config = T.Mask2FormerConfig(
        backbone_config=_swin(("stage1", "stage2", "stage3", "stage4")),
        feature_size=32,
        mask_feature_size=32,
        hidden_dim=32,
        encoder_feedforward_dim=16,
        encoder_layers=1,
        decoder_layers=2,
        num_attention_heads=2,
        dim_feedforward=16,
        num_queries=5,
        num_labels=3,
    )
    return T.Mask2FormerForUniversalSegmentation(config), {"pixel_values": _images()}


def oneformer() -> Case:
    config = T.OneFormerConfig(
        backbone_config=_swin(("stage1", "stage2", "stage3", "stage4")),
        conv_dim=32,
        mask_dim=32,
        hidden_dim=32,
        encoder_feedforward_dim=16,
        encoder_layers=1,
        decoder_layers=2,
        num_attention_heads=2,
        dim_feedforward=16,
        num_queries=5,
        text_encoder_width=16,
        text_encoder_num_layers=1,
        text_encoder_context_length=8,
        task_seq_len=8,
        text_encoder_n_ctx=2,
        query_dec_layers=1,
        num_labels=3,
        is_training=False,
    )
    task = torch.randint(0, 100, (2, 8), generator=torch.Generator().manual_seed(0))
    return T.OneFormerForUniversalSegmentation(config), {"pixel_values": _images(), "task_inputs": task}


def _d_fine_like(config_class: type) -> T.PretrainedConfig:
    # three levels with 3, 6, 3 points (D-FINE's published setting): the unequal-points path
    return config_class(
        backbone_config=_hgnet(), depth_mult=0.34, hidden_expansion=0.5, **{**_RT_DETR, "decoder_n_points": [3, 6, 3]}
    )


def d_fine() -> Case:
    return T.DFineForObjectDetection(_d_fine_like(T.DFineConfig)), {"pixel_values": _images()}


def deimv2() -> Case:
    return T.Deimv2ForObjectDetection(_d_fine_like(T.Deimv2Config)), {"pixel_values": _images()}


#: family name (``attnops.integrations.transformers.FAMILIES``) -> builder
BUILDERS: dict[str, Callable[[], Case]] = {
    fn.__name__: fn
    for fn in (
        deformable_detr,
        rt_detr,
        rt_detr_v2,
        grounding_dino,
        mm_grounding_dino,
        omdet_turbo,
        lw_detr,
        rf_detr,
        pp_doclayout_v2,
        pp_doclayout_v3,
        pp_doclayout_v4,
        mask2former,
        oneformer,
        d_fine,
        deimv2,
    )
}


#: the jitter's seed per family where the default one puts a sample on a bilinear kink (see
#: test_integration_transformers.KINK): there two correct implementations may differ
SEEDS: dict[str, int] = {"deformable_detr": 2}


def jitter(model: torch.nn.Module, scale: float = 0.1, seed: int = 1) -> None:
    """Add ``scale``-sized noise to every parameter: no initial zero hides the attention core."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g).to(p.dtype))


def build(name: str, dtype: torch.dtype = torch.float32) -> Case:
    """The family's tiny model (eval mode, jittered, in ``dtype``) and its inputs."""
    torch.manual_seed(0)
    model, inputs = BUILDERS[name]()
    jitter(model, seed=SEEDS.get(name, 1))
    model = model.eval().to(dtype)
    inputs = {k: v.to(dtype) if v.is_floating_point() else v for k, v in inputs.items()}
    return model, inputs


def reset_caches(model: torch.nn.Module) -> None:
    """Empty OmDet-Turbo's text-embedding caches: they keep the first forward's autograd graph,
    which a second backward cannot go through again."""
    for module in model.modules():
        for name in ("language_cache_class", "language_cache_prompt"):
            cache = getattr(module, name, None)
            if cache is not None:
                cache.cache.clear()
