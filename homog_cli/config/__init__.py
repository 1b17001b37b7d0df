"""Every default of homog, declared once, in frozen dataclasses; TOML presets load over them.

A preset file has one table per section (``[robust]``, ``[features]``, ``[matching]``,
``[quality]``, ``[pipeline]``, ``[stitch]``, ``[align]``); a flag given on the command line wins over the
file, which wins over these defaults. Unknown sections or keys are an error naming the valid
ones, and every value is type- and range-checked (a boolean must be ``true`` or ``false``, not a
string). The presets that ship with homog (``default``, ``fast``, ``accurate``) are package data,
found by name (:data:`PRESETS`, read by :func:`homog_cli.io.read_config`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

from ..errors import InvalidInputError
from .choices import (BLENDERS, DETECTORS, INTERPOLATIONS, MATCHERS, MAX_ITERS, METHODS, OVERLAY_MODES, PRESETS,
                      SCORES)
from .align import AlignConfig
from .sections import FeatureConfig, MatchConfig, PipelineConfig, QualityConfig, RobustConfig, StitchConfig

__all__ = ["RobustConfig", "FeatureConfig", "MatchConfig", "QualityConfig", "PipelineConfig", "StitchConfig", "AlignConfig",
           "Config", "load_config", "config_from_dict", "METHODS", "SCORES", "DETECTORS", "MATCHERS", "BLENDERS",
           "INTERPOLATIONS", "OVERLAY_MODES", "PRESETS", "MAX_ITERS"]


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration; one attribute per section of a TOML preset."""

    robust: RobustConfig = field(default_factory=RobustConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    matching: MatchConfig = field(default_factory=MatchConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    stitch: StitchConfig = field(default_factory=StitchConfig)
    align: AlignConfig = field(default_factory=AlignConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


_SECTIONS = {"robust": RobustConfig, "features": FeatureConfig, "matching": MatchConfig, "quality": QualityConfig,
             "pipeline": PipelineConfig, "stitch": StitchConfig, "align": AlignConfig}

#: Keys that moved between sections: ``(section, old key) -> (section, new key)``, so that an old
#: preset is refused with a message naming the new place.
MOVED = {("pipeline", f"stitch_{k}"): ("stitch", k) for k in (
    "detect_scale", "prescreen_features", "prescreen_matches", "prescreen_inliers", "max_partners", "min_overlap",
    "adjust", "adjust_points")}


def _section_from_dict(cls, values: dict, where: str, section: str):
    valid = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - valid)
    for key in unknown:
        if (section, key) in MOVED:
            new_section, new_key = MOVED[(section, key)]
            raise InvalidInputError(f"{where}: [{section}] {key} moved to [{new_section}] {new_key}")
    if unknown:
        # A key of another section names where it lives ([pipeline] guided: in [matching]).
        home = [name for name, sec in _SECTIONS.items() if unknown[0] in {f.name for f in fields(sec)}]
        where_it_is = f" (it is a key of [{home[0]}])" if home else ""
        raise InvalidInputError(f"{where}: unknown key {unknown[0]!r} in [{section}]{where_it_is}; valid keys: "
                                f"{', '.join(sorted(valid))}")
    try:
        return cls(**values)
    except TypeError as exc:
        raise InvalidInputError(f"{where}: {exc}") from exc
    except InvalidInputError as exc:
        raise InvalidInputError(f"{where}: [{section}] {exc}") from exc


def config_from_dict(data: dict, base: Config | None = None, where: str = "config") -> Config:
    """Merge a nested dict (as parsed from TOML) over ``base`` (default: the built-in defaults).

    Raises
    ------
    InvalidInputError
        An unknown section or key (a moved key names its new place), or a value of the wrong
        type or out of range, naming the section and key.
    """
    base = base or Config()
    sections = {f.name: f for f in fields(Config)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise InvalidInputError(f"{where}: unknown section {unknown[0]!r}; valid sections: {', '.join(sections)}")
    updates = {}
    for name, value in data.items():
        if not isinstance(value, dict):
            raise InvalidInputError(f"{where}: [{name}] must be a table of keys")
        current = dataclasses.asdict(getattr(base, name))
        current.update(value)
        updates[name] = _section_from_dict(type(getattr(base, name)), current, where, name)
    return dataclasses.replace(base, **updates)


def load_config(text: str, where: str = "config") -> Config:
    """Parse TOML text (with :mod:`tomllib`) into a :class:`Config` over the defaults.

    Raises
    ------
    InvalidInputError
        Text that is not TOML, or any error of :func:`config_from_dict`.
    """
    import tomllib

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInputError(f"{where}: not valid TOML ({exc})") from exc
    except RecursionError as exc:
        raise InvalidInputError(f"{where}: TOML nested too deeply to read") from exc
    return config_from_dict(data, where=where)
