import json

import pytest

from echotrack.config import PRESETS, RETIRED_FIELDS, EchoTrackConfig, load_config
from echotrack.models import DEFAULT_DIR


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
        ({"heads.refer_motion": 1}, "heads.refer_motion"),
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


def test_the_default_preset_is_the_bundled_models_config():
    bundled = EchoTrackConfig.from_json(DEFAULT_DIR / "config.json")
    assert load_config("default") == bundled and bundled.name == "default"
    manifest = json.loads((DEFAULT_DIR / "manifest.json").read_text())
    assert EchoTrackConfig.from_dict(manifest["config"]) == bundled
    assert not set(RETIRED_FIELDS) & {f"{s}.{k}" for s, v in manifest["config"].items() if isinstance(v, dict)
                                      for k in v}  # the bundle's JSON no longer spells the retired fields


def _with(cfg: EchoTrackConfig, dotted: str, value) -> dict:
    data = cfg.to_dict()
    section, name = dotted.split(".")
    data[section][name] = value
    return data


@pytest.mark.parametrize("dotted", sorted(RETIRED_FIELDS))
def test_a_retired_field_at_its_old_value_is_dropped_and_any_other_refused(dotted):
    """Old checkpoints (the bundled model.pt among them) embed configs that still hold the retired fields."""
    cfg = load_config("tiny")
    assert EchoTrackConfig.from_dict(_with(cfg, dotted, RETIRED_FIELDS[dotted])) == cfg
    new = {"transformer.fine_level": True, "transformer.fine_gate_init": 0.5, "heads.refer_box_grid": 3,
           "heads.refer_box_source": "image", "heads.refer_motion_lateral": True, "train.attribute_aux_weight": 0.5,
           "train.audio_speed_perturb": [0.9, 1.1], "train.speech_pool": "max", "train.fine_level_lr_multiplier": 2.0,
           "train.trainable": ["refer_embed"]}[dotted]
    with pytest.raises(ValueError, match=rf"config field '{dotted}' was removed .*needs an older EchoTrack"):
        EchoTrackConfig.from_dict(_with(cfg, dotted, new))
    with pytest.raises(ValueError, match="unknown field"):  # not a field any more: --set cannot name it
        cfg.replace(**{dotted: RETIRED_FIELDS[dotted]})


def test_a_retired_flag_is_not_confused_with_a_number():
    with pytest.raises(ValueError, match="'transformer.fine_level' was removed"):
        EchoTrackConfig.from_dict(_with(load_config("tiny"), "transformer.fine_level", 0))
