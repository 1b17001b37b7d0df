from pathlib import Path

import pytest

from homog_cli.config import Config, config_from_dict, load_config
from homog_cli.errors import InvalidInputError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_presets_load(path):
    cfg = load_config(path.read_text(), where=path.name)
    assert isinstance(cfg, Config)


def test_default_preset_equals_the_dataclass_defaults():
    assert load_config((CONFIGS / "default.toml").read_text()) == Config()


def test_default_preset_lists_every_key():
    # "configs/default.toml lists every option": a key added to config.py must be written there.
    import dataclasses
    import tomllib

    data = tomllib.loads((CONFIGS / "default.toml").read_text())
    for f in dataclasses.fields(Config):
        section = getattr(Config(), f.name)
        missing = {g.name for g in dataclasses.fields(section)} - set(data.get(f.name, {}))
        assert not missing, (f.name, missing)


def test_unknown_keys_and_sections_are_rejected():
    with pytest.raises(InvalidInputError, match=r"unknown key 'guided' in \[pipeline\] \(it is a key of \[matching\]\)"):
        config_from_dict({"pipeline": {"guided": True}})
    with pytest.raises(InvalidInputError, match="unknown key 'threshhold'.*valid keys"):
        load_config("[robust]\nthreshhold = 3\n")
    with pytest.raises(InvalidInputError, match="unknown section 'robustness'"):
        load_config("[robustness]\nthreshold = 3\n")
    with pytest.raises(InvalidInputError, match="not valid TOML"):
        load_config("[robust\n")
    with pytest.raises(InvalidInputError, match="threshold"):
        load_config("[robust]\nthreshold = -1\n")
    with pytest.raises(InvalidInputError, match="detector"):
        load_config("[features]\ndetector = 'surf'\n")


def test_merge_order():
    base = load_config("[robust]\nthreshold = 5.0\nmax_iters = 100\n")
    cfg = config_from_dict({"robust": {"max_iters": 7}}, base=base)
    assert cfg.robust.threshold == 5.0 and cfg.robust.max_iters == 7


def test_adjust_loss_scale_is_auto_or_a_positive_number():
    assert Config().stitch.adjust_loss_scale == "auto"
    assert load_config("[stitch]\nadjust_loss_scale = 0.5\n").stitch.adjust_loss_scale == 0.5
    for bad in ("'l1'", "0", "-2.0", "true"):
        with pytest.raises(InvalidInputError, match='adjust_loss_scale: expected "auto" or a number'):
            load_config(f"[stitch]\nadjust_loss_scale = {bad}\n")
