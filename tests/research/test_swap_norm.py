"""research/swap_norm.py: a GroupNorm model's backbone turned into one with fixed, foldable statistics."""

import onnx
import pytest
import torch

import swap_norm
from echotrack.config import load_config
from export.onnx_export import export_graph, graph_specs
from model.network.backbone import AffineBatchNorm2d, FrozenBatchNorm2d
from model.network.echotrack import build_echotrack


def _group_norm_model():
    cfg = load_config("tiny").replace(**{"backbone.norm": "group_norm"})
    return build_echotrack(cfg).eval(), cfg


def test_the_swapped_model_has_the_sources_weights_and_trainable_scales():
    teacher, cfg = _group_norm_model()
    student, student_cfg = swap_norm.swapped_model(teacher, cfg)
    assert student_cfg.backbone.norm == "affine_bn"
    norms = swap_norm.affine_norms(student)
    assert norms and not any(isinstance(m, torch.nn.GroupNorm) for m in student.backbone.modules())
    assert all(m.weight.requires_grad and m.bias.requires_grad for m in norms)
    teacher_state = teacher.state_dict()
    for name, value in student.state_dict().items():
        if not name.endswith(("running_mean", "running_var")):
            torch.testing.assert_close(value, teacher_state[name], msg=name)
    # the same keys as frozen_bn: a frozen-BN model of the same config loads it
    frozen = build_echotrack(cfg.replace(**{"backbone.norm": "frozen_bn"}))
    frozen.load_state_dict(student.state_dict())
    assert any(isinstance(m, FrozenBatchNorm2d) and not isinstance(m, AffineBatchNorm2d) for m in frozen.modules())


def test_calibration_normalises_every_layer_of_its_batch():
    teacher, cfg = _group_norm_model()
    student, _ = swap_norm.swapped_model(teacher, cfg)
    with torch.no_grad():
        for m in swap_norm.affine_norms(student):
            m.weight.uniform_(0.5, 2.0)
            m.bias.uniform_(-0.5, 0.5)
    batch = torch.randn(4, 3, cfg.input.image_height, cfg.input.image_width)
    swap_norm.calibrate(student, [batch])
    outputs = {}
    hooks = [m.register_forward_hook(lambda m, _i, out: outputs.__setitem__(m, out.clone()))  # before the in-place ReLU
             for m in swap_norm.affine_norms(student)]
    with torch.no_grad():
        student.backbone(batch)
    for h in hooks:
        h.remove()
    assert len(outputs) == len(swap_norm.affine_norms(student))
    for m, out in outputs.items():  # with the statistics fixed, each output has the mean and spread set by its affine
        torch.testing.assert_close(out.mean(dim=(0, 2, 3)), m.bias, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out.std(dim=(0, 2, 3), unbiased=False), m.weight.abs(), atol=1e-3, rtol=1e-3)


def test_the_script_distils_resumes_and_keeps_the_speech_head(synth_data, tmp_path):
    teacher, cfg = _group_norm_model()
    source = tmp_path / "model.pt"
    torch.save({"model": teacher.state_dict(), "config": cfg.to_dict(), "epoch": 3,
                "speech": {"vocab": ["red"], "head": {}}}, source)
    out = tmp_path / "out"
    common = ["--from", str(source), "--data", str(synth_data), "--out", str(out), "--batch", "2", "--lr", "3e-3",
              "--calibrate-frames", "4", "--eval-frames", "2", "--save-every", "5", "--threads", "1"]
    swap_norm.main([*common, "--steps", "10"])
    swap_norm.main([*common, "--steps", "20", "--resume"])
    saved = torch.load(out / "model.pt", weights_only=False)
    assert saved["config"]["backbone"]["norm"] == "affine_bn" and saved["epoch"] == 3
    assert saved["speech"]["vocab"] == ["red"]
    history = saved["swap_norm"]["history"]
    assert [h["step"] for h in history] == [0, 5, 10, 15, 20]
    assert len(history[0]["relative_error"]) == cfg.transformer.num_feature_levels
    assert history[-1]["loss"] < history[1]["loss"]  # it learns, across the resume too
    model = build_echotrack(load_config("tiny").replace(**{"backbone.norm": "affine_bn"}))
    model.load_state_dict(saved["model"])
    # the rest of the model is the source's
    for name, value in model.state_dict().items():
        if not name.startswith(("backbone.", "input_proj.")):
            torch.testing.assert_close(value, saved["model"][name])
            torch.testing.assert_close(value, teacher.state_dict()[name], msg=name)


def test_its_backbone_graph_keeps_no_normalisation_between_the_convolutions(tmp_path):
    teacher, cfg = _group_norm_model()
    student, student_cfg = swap_norm.swapped_model(teacher, cfg)

    def norms(model, model_cfg, name):
        spec = next(s for s in graph_specs(model.eval(), model_cfg) if s.name == "backbone")
        graph = onnx.load(str(export_graph(spec, tmp_path / f"{name}.onnx")))
        return sum(n.op_type in ("InstanceNormalization", "GroupNormalization") for n in graph.graph.node)

    # only the input projection's GroupNorms stay (one per feature level); the ResNet's are per-channel affines
    assert norms(student, student_cfg, "affine") == cfg.transformer.num_feature_levels
    assert norms(teacher, cfg, "group") > cfg.transformer.num_feature_levels


def test_the_learning_rate_decays_on_a_cosine_from_lr_to_lr_final():
    lr = [swap_norm.learning_rate(s, 100, 3e-4, 1e-5) for s in range(101)]
    assert lr[0] == pytest.approx(3e-4) and lr[100] == pytest.approx(1e-5)
    assert lr[50] == pytest.approx((3e-4 + 1e-5) / 2)
    assert all(a > b for a, b in zip(lr, lr[1:]))
