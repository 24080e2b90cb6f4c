import json

import pytest

from echotrack.config import PRESETS, EchoTrackConfig, load_config


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load_and_round_trip(name, tmp_path):
    cfg = load_config(name)
    assert cfg.name == name
    path = tmp_path / "cfg.json"
    cfg.to_json(path)
    assert load_config(path) == cfg


def test_paper_preset_matches_the_paper():
    cfg = load_config("paper")
    t = cfg.transformer
    assert (cfg.backbone.depth, t.enc_layers, t.dec_layers, t.d_model, t.num_heads) == (50, 6, 6, 256, 8)
    assert (t.dim_feedforward, t.num_queries, t.num_feature_levels, t.dec_points) == (1024, 300, 4, 4)
    assert (cfg.query_encoder.hidden_size, cfg.query_encoder.num_layers, cfg.query_encoder.freeze) == (768, 12, True)
    loss = cfg.loss
    assert (loss.cls_weight, loss.giou_weight, loss.l1_weight, loss.act_weight) == (2, 2, 5, 2)
    assert (cfg.tracker.det_threshold, cfg.tracker.refer_threshold) == (0.7, 0.5)


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"fusion.kind": "concat"}, "fusion.kind"),
        ({"fusion.kind": "xattn"}, "fusion.use_frequency"),
        ({"fusion.kind": "bixatt", "fusion.use_g_a2v": False, "fusion.use_g_v2a": False}, "fusion.use_frequency"),
        ({"transformer.d_model": 33}, "transformer.num_heads"),
        ({"fusion.num_heads": 3}, "fusion.num_heads"),
        ({"backbone.depth": 101}, "backbone.depth"),
        ({"heads.refer_head": "mlp"}, "heads.refer_head"),
        ({"input.image_height": 100}, "input.image_height"),
        ({"tracker.keep_threshold": 0.9}, "tracker.keep_threshold"),
        ({"tracker.refer_momentum": 1.0}, "tracker.refer_momentum"),
        ({"transformer.num_feature_levels": 5}, "transformer.num_feature_levels"),
        ({"query_encoder.kind": "wav2vec"}, "query_encoder.kind"),
        ({"loss.l1_weight": -1}, "loss.l1_weight"),
        ({"train.attribute_aux_weight": -0.5}, "train.attribute_aux_weight"),
        ({"train.trainable": []}, "train.trainable"),
        ({"train.trainable": ["refer_embed", ""]}, "train.trainable"),
    ],
)
def test_bad_combinations_name_the_field(override, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        load_config("tiny").replace(**override)


def test_ablation_switches_are_config_fields():
    base = load_config("tiny")
    ablations = [
        {"fusion.kind": "xattn", "fusion.use_frequency": False, "fusion.use_g_a2v": False,
         "fusion.use_g_v2a": False, "heads.refer_head": "linear"},
        {"fusion.use_g_a2v": False},
        {"fusion.use_g_v2a": False},
        {"fusion.use_frequency": False},
        {"loss.act_weight": 4.0},
    ]
    for override in ablations:
        cfg = base.replace(**override)
        for key, value in override.items():
            section, name = key.split(".")
            assert getattr(getattr(cfg, section), name) == value


def test_unknown_fields_and_files_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="fusion.colour"):
        EchoTrackConfig.from_dict({"fusion": {"colour": 1}})
    with pytest.raises(ValueError, match="unknown config"):
        load_config("large")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_config(bad)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_config(tmp_path / "missing.json")
    assert json.loads(load_config("edge").to_json())["name"] == "edge"
