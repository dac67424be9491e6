"""posehead model: presets build, run forward/backward on CPU, aggregation, refinement, API errors."""

import pytest
import torch

import posehead
from posehead import geometry as G
from posehead.losses import HungarianPoseLoss
from posehead.models.aggregation import QueryAggregation
from posehead.models.heads import PoseHeadSet, decode_predictions

PRESETS = posehead.list_presets()
C = 3


ALL = PRESETS


def tiny(preset, **kw):
    base = dict(
        d_model=32,
        n_heads=4,
        ffn_dim=64,
        encoder_layers=1,
        decoder_layers=2,
        num_classes=C,
        num_objects=5,
        dropout=0.0,
        stem_channels=8,
    )
    if preset == "model_a":
        base["window_size"] = 4
    base.update(kw)
    torch.manual_seed(0)
    return posehead.build_model(preset, **base)


def inputs(B=2, H=64, W=96, seed=0):
    gen = torch.Generator().manual_seed(seed)
    K = torch.tensor([[80.0, 0.0, W / 2], [0.0, 80.0, H / 2], [0.0, 0.0, 1.0]]).expand(B, 3, 3).clone()
    return torch.rand(B, 3, H, W, generator=gen), K


def targets_for(B, seed=0):
    gen = torch.Generator().manual_seed(seed)
    out = []
    for b in range(B):
        n = 1 + b
        kp = torch.rand(n, 32, 2, generator=gen)
        out.append(
            {
                "labels": torch.randint(0, C, (n,), generator=gen),
                "boxes": torch.cat(
                    (0.3 + 0.4 * torch.rand(n, 2, generator=gen), 0.1 + 0.2 * torch.rand(n, 2, generator=gen)), -1
                ),
                "keypoints": kp,
                "rotation": G.rot6d_to_matrix(torch.randn(n, 6, generator=gen)),
                "translation": torch.cat(
                    (0.1 * torch.randn(n, 2, generator=gen), 1 + 0.1 * torch.rand(n, 1, generator=gen)), -1
                ),
            }
        )
    return out


def criterion():
    return HungarianPoseLoss(
        C, torch.randn(C, 30, 3, generator=torch.Generator().manual_seed(1)) * 0.05, [False, True, False]
    )


def check_outputs(out, B, N, layers):
    assert out["pred_logits"].shape == (B, N, C + 1)
    assert out["pred_boxes"].shape == (B, N, 4)
    assert out["pred_keypoints"].shape == (B, N, 32, 2)
    assert out["pred_rotation"].shape == (B, N, 3, 3)
    assert out["pred_translation"].shape == (B, N, 3)
    assert len(out["aux_outputs"]) == layers - 1
    for o in [out, *out["aux_outputs"]]:
        for k, v in o.items():
            if k != "aux_outputs":
                assert torch.isfinite(v).all(), k
        R = o["pred_rotation"]
        torch.testing.assert_close(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-4, rtol=0)
        assert ((o["pred_boxes"] > 0) & (o["pred_boxes"] < 1)).all()


@pytest.mark.parametrize("refine", [False, True])
@pytest.mark.parametrize("preset", ALL)
def test_preset_forward_backward_and_one_step(preset, refine):
    model = tiny(preset, refine=refine)
    images, K = inputs()
    out = model(images, K)
    check_outputs(out, 2, 5, 2)
    loss = criterion()(out, targets_for(2))["loss"]
    loss.backward()
    params = dict(model.named_parameters())
    no_grad = [n for n, p in params.items() if p.grad is None]
    # only Swin's LayerNorm of the stride-4 stage, which the decoder does not read, is unused
    assert all(n.startswith("encoder.stages.norms.0.") for n in no_grad), no_grad
    assert all(torch.isfinite(p.grad).all() for p in params.values() if p.grad is not None)
    before = {n: p.detach().clone() for n, p in params.items()}
    torch.optim.SGD(model.parameters(), lr=0.1).step()
    with_grad = [n for n, p in params.items() if p.grad is not None and p.grad.abs().sum() > 0]
    # Zero gradients at the first step, by initialisation only: the hidden layers of the
    # zero-initialised Δ geometry heads, and (deformable encoder) the level embedding, which
    # reaches the output only through MSDeformAttn's zero-initialised offset/weight layers.
    frozen_by_init = {
        n
        for n in params
        if refine and n.startswith("heads.sets.1.") and "embed.layers.2." not in n and "class" not in n
    }
    if preset == "model_b":
        frozen_by_init.add("encoder.level_embed")
    assert set(with_grad) == set(params) - set(no_grad) - frozen_by_init
    changed = [n for n in with_grad if not torch.equal(before[n], params[n].detach())]
    assert changed == with_grad
    with torch.no_grad():
        assert not torch.equal(model(images, K)["pred_boxes"], out["pred_boxes"].detach())


@pytest.mark.parametrize("preset", ALL)
def test_odd_image_sizes_run(preset):
    model = tiny(preset).eval()
    images, K = inputs(B=1, H=50, W=75)
    with torch.no_grad():
        check_outputs(model(images, K), 1, 5, 2)


@pytest.mark.parametrize("preset", ALL)
def test_images_in_a_batch_do_not_interact(preset):
    model = tiny(preset).eval()
    images, K = inputs(B=3)
    with torch.no_grad():
        batched = model(images, K)
        single = model(images[1:2], K[1:2])
    for k in ("pred_logits", "pred_boxes", "pred_keypoints", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(batched[k][1:2], single[k], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("preset", ALL)
def test_aggregation_decoder_sees_n_times_m_queries(preset):
    model = tiny(preset, num_objects=20, aggregation=3, decoder_layers=2)
    seen = {}

    def hook(module, args, output):
        seen["tgt"], seen["query_pos"], seen["out"] = args[0].shape, args[1].shape, output.shape

    model.decoder.register_forward_hook(hook)
    images, K = inputs(B=2)
    out = model(images, K)
    assert seen["tgt"] == (2, 60, 32) and seen["query_pos"] == (2, 60, 32)
    assert seen["out"] == (2, 2, 60, 32)  # (layers, B, N*m, d)
    check_outputs(out, 2, 20, 2)
    assert model.heads.sets[0].class_embed.in_features == 96  # heads see d*m


def test_query_aggregation_concatenates_consecutive_queries():
    x = torch.randn(2, 4, 12, 5)
    y = QueryAggregation(3)(x)
    assert y.shape == (2, 4, 4, 15)
    torch.testing.assert_close(y[1, 2, 3], torch.cat([x[1, 2, 9], x[1, 2, 10], x[1, 2, 11]]))
    torch.testing.assert_close(QueryAggregation(1)(x), x)
    with pytest.raises(ValueError, match="divisible by m=5"):
        QueryAggregation(5)(x)
    with pytest.raises(ValueError, match="m must be"):
        QueryAggregation(0)


@pytest.mark.parametrize("refine", [False, True])
def test_aux_outputs_length_and_refinement_adds_deltas(refine):
    model = tiny("baseline", decoder_layers=3, refine=refine).eval()
    assert len(model.heads.sets) == (3 if refine else 1)
    captured = {}
    model.decoder.register_forward_hook(lambda m, a, o: captured.update(hs=o))
    images, K = inputs()
    with torch.no_grad():
        for s in model.heads.sets[1:]:  # make the Δ heads non-trivial
            for p in s.parameters():
                p.add_(0.05 * torch.randn_like(p))
        out = model(images, K)
    layers = [*out["aux_outputs"], out]
    assert len(out["aux_outputs"]) == 2
    objects = model.aggregation(captured["hs"])
    with torch.no_grad():
        for l in range(1, 3):
            raw = model.heads.sets[l if refine else 0](objects[l])
            logit = torch.logit(layers[l]["pred_boxes"].double()) - (
                torch.logit(layers[l - 1]["pred_boxes"].double()) if refine else 0
            )
            torch.testing.assert_close(logit.float(), raw["box"], atol=2e-4, rtol=1e-3)
            dlogits = layers[l]["pred_logits"] - (layers[l - 1]["pred_logits"] if refine else 0)
            torch.testing.assert_close(dlogits, raw["logits"], atol=1e-5, rtol=1e-5)


def test_refinement_starts_as_identity():
    model = tiny("baseline", decoder_layers=3, refine=True).eval()
    images, K = inputs()
    with torch.no_grad():
        out = model(images, K)
    # Δ geometry heads start at zero, so the later layers repeat layer 0's geometry
    for k in ("pred_boxes", "pred_keypoints", "pred_rotation", "pred_translation"):
        torch.testing.assert_close(out[k], out["aux_outputs"][0][k])


def test_translation_is_the_back_projected_centroid():
    gen = torch.Generator().manual_seed(0)
    heads = PoseHeadSet(16, 16, C)
    raw = heads(torch.randn(2, 4, 16, generator=gen))
    K = torch.tensor([[500.0, 0.5, 300.0], [0.0, 520.0, 250.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    out = decode_predictions(raw, (480, 640), K)
    uv = G.project(out["pred_translation"][:, :, None], K[:, None])[:, :, 0]  # [2, 4, 2]
    torch.testing.assert_close(uv / torch.tensor([640.0, 480.0]), raw["centroid_depth"][..., :2], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["pred_translation"][..., 2], raw["centroid_depth"][..., 2].exp())
    torch.testing.assert_close(out["pred_rotation"], G.rot6d_to_matrix(raw["rot6d"]))


def test_reference_and_auto_implementations_agree():
    images, K = inputs()
    for preset in ("baseline", "model_a", "model_c"):
        a = tiny(preset).eval()
        r = tiny(preset, impl="reference").eval()
        r.load_state_dict(a.state_dict())
        with torch.no_grad():
            oa, orf = a(images, K), r(images, K)
        torch.testing.assert_close(oa["pred_boxes"], orf["pred_boxes"], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(oa["pred_translation"], orf["pred_translation"], atol=1e-4, rtol=1e-4)


def test_public_api_and_errors():
    assert posehead.list_presets() == PRESETS
    cfg = posehead.get_config("model_b", n_points=16, aggregation=2)
    assert cfg.n_points == 16 and cfg.num_queries == 40 and cfg.encoder == "deformable"
    assert posehead.get_config("baseline").num_classes == 21 and posehead.get_config("baseline").num_objects == 20
    with pytest.raises(ValueError, match="presets: baseline, model_a, model_b, model_c"):
        posehead.build_model("model_z")
    with pytest.raises(ValueError, match=r"unknown override.*\['num_querys'\].*valid overrides:.*num_objects"):
        posehead.build_model("baseline", num_querys=5)
    with pytest.raises(ValueError, match="divisible by n_heads"):
        posehead.build_model("baseline", d_model=30, n_heads=4)
    with pytest.raises(ValueError, match="aggregation must be a positive int"):
        posehead.build_model("baseline", aggregation=0)
    with pytest.raises(ValueError, match="encoder must be one of"):
        posehead.build_model("baseline", encoder="linear")
    with pytest.raises(ValueError, match="unknown operator families"):
        posehead.get_config("baseline", impl={"globl": "reference"})
    model = tiny("baseline")
    images, K = inputs()
    with pytest.raises(ValueError, match=r"images must have shape \(B, 3, H, W\)"):
        model(images[:, :2], K)
    with pytest.raises(ValueError, match=r"K must have shape \(B, 3, 3\)"):
        model(images, K[:1])


@pytest.mark.parametrize("preset", ALL)
def test_default_sizes_build_and_example_inputs(preset):
    # the default-width models construct (no forward at 480x640: too slow for this suite)
    model = posehead.build_model(preset)
    n = sum(p.numel() for p in model.parameters())
    assert 1e6 < n < 1e8, (preset, n)
    assert model.config.d_model == 256 and model.config.num_objects == 20 and model.config.num_classes == 21
    images, K = model.example_inputs(2)
    assert images.shape == (2, 3, 480, 640) and K.shape == (2, 3, 3)
    assert K[0, 0, 2].item() == pytest.approx(312.9869) and K[1, 2, 2].item() == 1.0


def test_per_family_impl_reaches_each_operator():
    model = tiny("model_b", impl={"deformable": "reference"})
    assert model.encoder.layers[0].self_attn.impl == "reference"
    assert model.decoder.layers[0].cross_attn.impl == "reference"
    assert model.decoder.layers[0].self_attn.impl == "auto"  # global: not named, so auto
    everywhere = tiny("model_b", impl="reference")
    assert everywhere.decoder.layers[0].self_attn.impl == "reference"
    images, K = inputs()
    everywhere.load_state_dict(model.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(
            model.eval()(images, K)["pred_boxes"], everywhere.eval()(images, K)["pred_boxes"], atol=1e-4, rtol=1e-4
        )


@pytest.mark.parametrize("aggregation", [1, 3])
def test_deformable_decoder_predictions_are_anchored_to_reference_points(aggregation):
    """Deformable DETR's convention: box centre, keypoints and centroid are predicted relative
    to the reference point each object's queries sample around (mean over the m queries)."""
    model = tiny("model_b", aggregation=aggregation).eval()
    head = model.heads.sets[0]
    with torch.no_grad():  # heads that output only their (zero) bias: predictions = anchors
        for mlp in (head.box_embed, head.keypoint_embed, head.translation_embed):
            mlp.last.weight.zero_()
            mlp.last.bias.zero_()
        torch.nn.init.normal_(model.query_pos.weight)  # spread the reference points
        images, K = inputs()
        out = model(images, K)
        ref = model.decoder.initial_reference_points(model.query_pos.weight[None].expand(2, -1, -1))
    anchors = ref.unflatten(1, (-1, aggregation)).mean(2)  # [B, N, 2]
    assert anchors.std() > 0.05  # the check below would be vacuous with all anchors alike
    torch.testing.assert_close(out["pred_boxes"][..., :2], anchors, atol=1e-4, rtol=0)
    torch.testing.assert_close(out["pred_keypoints"], anchors[:, :, None].expand(-1, -1, 32, -1), atol=1e-6, rtol=0)
    uv = G.project(out["pred_translation"][:, :, None], K[:, None])[:, :, 0] / torch.tensor([96.0, 64.0])
    torch.testing.assert_close(uv, anchors, atol=1e-4, rtol=0)


@pytest.mark.parametrize(
    "field, bad, match",
    [
        # the CLI's --set refine=False arrives as the string "False" (not JSON): it was truthy
        ("refine", "False", "refine must be True or False"),
        ("refine", 1, "refine must be True or False"),
        ("normalize_input", "no", "normalize_input must be True or False"),
        # a float or a string failed deep in the builders ("'<' not supported", "out_channels
        # must be divisible by groups", "'float' object cannot be interpreted as an integer")
        ("encoder_layers", 1.5, "encoder_layers must be an int"),
        ("encoder_layers", "2", "encoder_layers must be an int"),
        ("stem_channels", 2.5, "stem_channels must be an int >= 0"),
        ("stem_channels", "8", "stem_channels must be an int >= 0"),
        ("dropout", "x", r"dropout must be a number in \[0, 1\)"),
        ("dropout", 1.0, r"dropout must be a number in \[0, 1\)"),
        ("dropout", float("nan"), r"dropout must be a number in \[0, 1\)"),
        # image_size was not checked at all, and broke example_inputs, FLOP counts and export later
        ("image_size", (96,), r"image_size must be \(H, W\)"),
        ("image_size", "ab", r"image_size must be \(H, W\)"),
        ("image_size", (0, 0), r"image_size must be \(H, W\)"),
        ("image_size", (96.0, 128), r"image_size must be \(H, W\)"),
    ],
)
def test_config_fields_of_the_wrong_type_are_named(field, bad, match):
    with pytest.raises(ValueError, match=match):
        posehead.get_config("baseline", **{field: bad})


def test_config_accepts_the_json_forms_of_valid_values():
    cfg = posehead.get_config("baseline", image_size=[32, 48], dropout=0, refine=False, encoder_layers=0)
    assert cfg.image_size == (32, 48) and cfg.dropout == 0 and cfg.refine is False


def test_images_without_pixels_are_named_and_another_float_dtype_runs():
    model = tiny("baseline").eval()
    images, K = inputs(B=1)
    # an image of height or width 0 raised RuntimeError deep in the stem ("Kernel size can't be
    # greater than actual input size")
    for bad in (images[:, :, :0], images[:, :, :, :0]):
        with pytest.raises(ValueError, match=r"images must have H, W >= 1"):
            model(bad, K)
    # float64 (or float16) images into a float32 model raised "expected scalar type Double but found Float"
    with torch.no_grad():
        want = model(images, K)["pred_translation"]
        for dtype in (torch.float64, torch.float16):
            got = model(images.to(dtype), K)["pred_translation"]
            assert got.dtype == torch.float32
            torch.testing.assert_close(got, want, atol=1e-2 if dtype == torch.float16 else 1e-5, rtol=1e-2)
