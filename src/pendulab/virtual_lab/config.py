"""Configuration of the virtual lab: :class:`LabConfig`, its TOML presets and files.

A :class:`LabConfig` has seven sections, one per part of the rig
(:mod:`pendulab.virtual_lab.sections`: plant, loop, sensors, actuator, safety, protocol,
and the unmodelled effects); ``LabConfig()`` is the ``quanser-ip02`` preset.

Presets are TOML files in ``pendulab/virtual_lab/presets`` (``ideal``, ``quanser-ip02``),
and the hidden rigs ``unknown:SEED`` (:mod:`pendulab.virtual_lab.unknown`); a user file
has the same schema. Any key left out of a user file takes the value of its
``base`` preset (``base = "ideal"``; default ``quanser-ip02``). Every value is validated
when a config is built (:meth:`LabConfig.validated`, :mod:`pendulab.virtual_lab.checks`);
a bad one is a single-line :class:`~pendulab.errors.PendulabError` naming the file or
preset, the section and the key, and the allowed range::

    rig.toml [loop]: rate = 2000 is out of range: allowed (0, 1000] Hz (at most ...)

The section dataclasses and the tap parser are re-exported here, so that
``pendulab.virtual_lab.config`` is the one import for configuring the lab.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pendulab._internal.budget import check_disk, check_memory
from pendulab._internal.validate import check_choice, check_keys, out_of_range
from pendulab.errors import PendulabError
from pendulab.simulation import MAX_PLANT_STEPS, steps_in
from pendulab.virtual_lab.checks import check_section, check_sections
from pendulab.virtual_lab.sections import (
    CART_COUNT,
    PENDULUM_COUNT,
    PRESETS,
    SECTIONS,
    ActuatorConfig,
    EffectsConfig,
    LoopConfig,
    PlantConfig,
    ProtocolConfig,
    SafetyConfig,
    SensorConfig,
    Tap,
    parse_tap,
    parse_taps,
)
from pendulab.virtual_lab.unknown import is_unknown, parse_unknown, unknown_sections

__all__ = [
    "CART_COUNT", "CSV_ROW_BYTES", "PENDULUM_COUNT", "PRESETS", "RECORD_BYTES", "SECTIONS",
    "ActuatorConfig", "EffectsConfig", "LabConfig", "LoopConfig", "PlantConfig", "ProtocolConfig",
    "SafetyConfig", "SensorConfig", "Tap", "check_resources", "from_mapping", "load_config",
    "parse_tap", "parse_taps", "preset",
]

#: Bytes the lab holds per run, controller sample and controller: the record (true state,
#: measured positions, estimated velocities, two voltages: 10 x 8 B, and a flag), the
#: noise draws (2 x 8 B), and the copies made on the way out of the compiled loop (x2).
RECORD_BYTES = 2 * (10 * 8 + 1 + 2 * 8)
#: Bytes of one row of a run CSV (a pendulab.log/1 file: 11 columns, each number the
#: shortest text that reads back exactly, at most 24 characters; about 200 measured).
CSV_ROW_BYTES = 270


@dataclass(frozen=True)
class LabConfig:
    """The whole virtual lab. ``LabConfig()`` is the ``quanser-ip02`` preset."""

    name: str = "quanser-ip02"
    description: str = "Quanser IP02 with the long pendulum, as in QUANSER-IP02.md"
    plant: PlantConfig = dataclasses.field(default_factory=PlantConfig)
    loop: LoopConfig = dataclasses.field(default_factory=LoopConfig)
    sensors: SensorConfig = dataclasses.field(default_factory=SensorConfig)
    actuator: ActuatorConfig = dataclasses.field(default_factory=ActuatorConfig)
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    protocol: ProtocolConfig = dataclasses.field(default_factory=ProtocolConfig)
    effects: EffectsConfig = dataclasses.field(default_factory=EffectsConfig)

    @property
    def period(self) -> float:
        """Controller period T = 1 / rate (s)."""
        return 1.0 / self.loop.rate

    @property
    def substeps(self) -> int:
        """Plant steps per controller period."""
        return steps_in(self.period, self.plant.h)

    @property
    def n_samples(self) -> int:
        """Controller samples in one run."""
        return steps_in(self.protocol.duration, self.period)

    def velocity_lag(self, p: Any = None) -> float:
        """How late this loop's velocity estimates are at the pendulum's frequency (s;
        :func:`pendulab.sensing.estimate_lag`, ``p`` the nominal parameters)."""
        from pendulab.params import Params
        from pendulab.sensing import estimate_lag

        se = self.sensors
        return estimate_lag(se.velocity, self.period, Params() if p is None else p,
                            2 * math.pi * se.filter_cutoff_hz, se.filter_damping,
                            se.filter_method)

    def replace(self, source: str = "LabConfig", **sections: Mapping[str, Any]) -> LabConfig:
        """A validated copy with fields changed, e.g. ``replace(loop={"delay": 2})``.
        ``source`` names where the changes come from in error messages."""
        changes = {}
        for name, values in sections.items():
            values = check_section(source, name, values)
            changes[name] = dataclasses.replace(getattr(self, name), **values)
        return dataclasses.replace(self, **changes).validated(source)

    def validated(self, source: str = "LabConfig") -> LabConfig:
        """This config with every field checked and normalised (floats, tuples); a run
        takes at most :data:`~pendulab.simulation.MAX_PLANT_STEPS` plant steps."""
        cfg = dataclasses.replace(self, **check_sections(self, source))
        h, duration = cfg.plant.h, cfg.protocol.duration
        if duration / h > MAX_PLANT_STEPS * (1 + 1e-12):
            raise out_of_range(f"{source} [protocol]", "duration", duration,
                               f"(0, {MAX_PLANT_STEPS * h:g}] s: at most "
                               f"{MAX_PLANT_STEPS:.0e} plant steps of [plant] h = {h:g} s")
        return cfg

    @property
    def hidden(self) -> bool:
        """Whether this is a hidden rig (``unknown:SEED``), whose files do not show it."""
        if not is_unknown(self.name):
            return False
        try:
            parse_unknown(self.name)
        except PendulabError:
            return False
        return True

    def to_dict(self, reveal: bool = True) -> dict[str, Any]:
        """The TOML layout: name, description and one table per section. A hidden rig
        without ``reveal``: ``base = "unknown:SEED"`` and only the keys that differ from
        it (what the user changed), so the file reloads equal and shows nothing hidden."""
        if self.hidden and not reveal:
            full, base = self.to_dict(), preset(self.name).to_dict()
            out: dict[str, Any] = {"name": self.name, "description": self.description,
                                   "base": self.name}
            for name in SECTIONS:
                diff = {k: v for k, v in full[name].items() if v != base[name][k]}
                if diff:
                    out[name] = diff
            return out
        out = {"name": self.name, "description": self.description}
        for name in SECTIONS:
            sec = dataclasses.asdict(getattr(self, name))
            if name == "protocol":
                sec["initial_box"] = list(sec["initial_box"])
                sec["taps"] = [f"{t.time!r}:{t.angle!r}rad" for t in getattr(self, name).taps]
            if name == "plant":
                sec["param_offset"] = dict(sec["param_offset"])
                sec["param_spread"] = dict(sec["param_spread"])
            out[name] = sec
        return out

    def to_toml(self, path: str | Path, reveal: bool = False) -> None:
        """Write atomically, as a preset file that :func:`load_config` reads back equal
        (a hidden rig as its name and the changes to it, unless ``reveal``)."""
        import tomli_w

        from pendulab._internal.io import atomic_write_text

        header = ("# pendulab virtual-lab configuration (SI units: m, rad, s, V, N; rates "
                  "in Hz)\n# schema: docs/virtual-lab.md\n\n")
        atomic_write_text(path, header + tomli_w.dumps(self.to_dict(reveal)))


def check_resources(cfg: LabConfig, controllers: int = 1, out: str | Path | None = None, *,
                    where: str = "lab", flag: str = "--duration",
                    remedy: str = "lower --duration or --runs, or give fewer --policy",
                    ) -> None:
    """Refuse, before the first run, a protocol whose records (:data:`RECORD_BYTES` per
    run, sample and controller, all kept until the report is written) would not fit in
    half the free memory, or whose run CSVs (:data:`CSV_ROW_BYTES` a row) would not fit on
    the disk that holds ``out`` (None: nothing written per run, as for sweeps)."""
    samples = cfg.n_samples * cfg.protocol.runs * controllers
    check_memory(where, flag, cfg.protocol.duration, samples * RECORD_BYTES, remedy)
    if out is not None:
        check_disk(where, flag, cfg.protocol.duration, samples * CSV_ROW_BYTES, out, remedy)


def from_mapping(data: Mapping[str, Any], source: str = "LabConfig") -> LabConfig:
    """Build a validated config from the TOML layout (missing keys: the base preset)."""
    if not isinstance(data, Mapping):
        raise PendulabError(f"{source}: expected a table")
    check_keys(source, data, ("name", "description", "base", *SECTIONS))
    base_name = data.get("base", "quanser-ip02")
    if is_unknown(base_name):
        parse_unknown(base_name, "base", source)
    else:
        check_choice(source, "base", base_name, PRESETS)
    # LabConfig() *is* quanser-ip02 (a test checks the shipped file against it); the
    # shipped presets spell out every key and name no base.
    base = preset(base_name) if "base" in data else LabConfig()
    cfg = dataclasses.replace(base, name=data.get("name", base.name),
                              description=data.get("description", base.description))
    return cfg.replace(source, **{name: data[name] for name in SECTIONS if name in data})


def preset(name: str) -> LabConfig:
    """A shipped preset by name: ``ideal``, ``quanser-ip02`` or a hidden rig
    ``unknown:SEED`` (:func:`pendulab.virtual_lab.unknown.unknown_sections` on
    ``quanser-ip02``)."""
    import tomllib

    if is_unknown(name):
        return from_mapping(unknown_sections(parse_unknown(name, "name", "preset")),
                            f"preset {name}")
    check_choice("preset", "name", name, PRESETS)
    text = resources.files("pendulab.virtual_lab").joinpath("presets", f"{name}.toml").read_text()
    return from_mapping(tomllib.loads(text), f"preset {name}")


def load_config(spec: str | Path | LabConfig, field: str = "preset",
                where: str = "load_config") -> LabConfig:
    """A validated :class:`LabConfig` from a preset name, a TOML file or a config.

    Parameters
    ----------
    spec
        ``"ideal"``, ``"quanser-ip02"``, a hidden rig ``"unknown:SEED"``, the path of a
        TOML file with the preset schema (``docs/virtual-lab.md``), or a
        :class:`LabConfig` (validated again).
    field, where
        The option or key that gave ``spec`` and where, for the error of an unknown name.

    Returns
    -------
    LabConfig
        Errors in a file name it and the section: ``rig.toml [loop]: ...``.

    >>> load_config("ideal").loop.rate
    100.0
    """
    if isinstance(spec, LabConfig):
        return spec.validated()
    text = str(spec)
    if text in PRESETS:
        return preset(text)
    if is_unknown(text):
        parse_unknown(text, field, where)
        return preset(text)
    path = Path(text)
    if path.suffix != ".toml" and not path.exists():
        raise out_of_range(where, field, text, f"one of {', '.join(PRESETS)}, unknown:SEED "
                           "(a hidden rig) or a TOML file")
    from pendulab._internal.io import read_toml

    data = read_toml(path, text, missing_hint=f" (a lab config: one of {', '.join(PRESETS)} "
                                              "or a TOML file)")
    return from_mapping(data, text)
