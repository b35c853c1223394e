import pytest
from pydantic import ValidationError

from afp.config import format_validation_error, load_config, parse_set


def test_parse_set_nested_and_typed():
    assert parse_set(["afp.lam=0.5", "policy.dim_model=64", "masks=none", "episodes=[0, 1]"]) == {
        "afp": {"lam": 0.5}, "policy": {"dim_model": 64}, "masks": "none", "episodes": [0, 1]}
    with pytest.raises(ValueError, match="key=value"):
        parse_set(["lam"])


def test_yaml_then_options_then_set(tmp_path):
    p = tmp_path / "run.yaml"
    p.write_text("adapter: act\ndataset: d\nsteps: 10\nafp: {lam: 0.2, mode: weighted}\n")
    cfg = load_config(p, options={"steps": 20, "seed": None}, sets=["afp.lam=0.9"])
    assert (cfg.steps, cfg.afp.lam, cfg.afp.mode, cfg.seed) == (20, 0.9, "weighted", 0)


def test_validation_errors_name_each_field():
    with pytest.raises(ValidationError) as e:
        load_config(options={"adapter": "act", "dataset": "d", "steps": 0}, sets=["afp.mode=sideways", "bogus=1"])
    text = format_validation_error(e.value)
    assert "steps" in text and "afp.mode" in text and "bogus" in text


def test_yaml_off_means_off(tmp_path):
    cfg = load_config(options={"adapter": "act", "dataset": "d"}, sets=["afp.mode=off"])
    assert cfg.afp.mode == "off" and not cfg.afp.active
    p = tmp_path / "run.yaml"
    p.write_text("adapter: act\ndataset: d\nafp:\n  mode: off\n")
    assert load_config(p).afp.mode == "off"
