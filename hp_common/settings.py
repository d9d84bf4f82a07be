"""Where every setting of a run comes from, in one place (docs/presets.md).

A program's settings are its config dataclass (WorkerConfig, PlannerServiceConfig, hp-run's sections),
resolved in layers, each over the one before:

    built-in default  <  preset for the env id (presets/*.toml)  <  --config FILE  <  command-line flags

Keys in a preset or config file are the program's flag names with underscores (`warmup_episodes` for
`--warmup-episodes`), under a `[worker]`, `[planner]` or `[launcher]` table. Every value is checked against
the field's type before anything starts; a bad key, type or env id raises ConfigError naming the key and the
file, which the programs turn into exit code 2. Pure Python (tomllib): the worker, the planner and the
launcher all read it, and it imports none of them.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

SECTIONS = ("worker", "planner", "launcher")
DEFAULT, PRESET, CONFIG, FLAG = "default", "preset", "config", "flag"
# The flags that steer resolution itself: not settings, never in a file, never compared on resume.
CONTROL_KEYS = frozenset({"config", "print_config", "override"})
RECORD_FILE = "resolved_config.json"
PRESETS_ENV = "HP_PRESETS_DIR"  # another presets folder (tests; a site's own presets)
# HP_PRESETS=off: no presets at all (built-in default < --config < flags), for the benchmark scripts, whose
# recorded commands in docs/results.md spell out every setting they ran with.
PRESETS_SWITCH = "HP_PRESETS"


class ConfigError(ValueError):
    """A config or preset file, or a resolved setting, is wrong: the message names the key and the file."""


# ---- the keys of a config dataclass ------------------------------------------------------------
@dataclass(frozen=True)
class Key:
    name: str  # the flag's name with underscores: `warmup_episodes` for --warmup-episodes
    path: tuple[str, ...]  # attributes from the top dataclass down to the field
    type: Any
    default: Any


def _unwrap(tp: Any) -> tuple[Any, tuple]:
    if typing.get_origin(tp) is typing.Annotated:
        args = typing.get_args(tp)
        return args[0], tuple(args[1:])
    return tp, ()


@functools.cache
def keys_of(cls: type) -> dict[str, Key]:
    """Flat keys of a config dataclass, as its tyro flags are named: a nested dataclass marked OmitArgPrefixes
    (and everything below it) gives its fields their own names; any other nested one prefixes them (`a.b`)."""
    import tyro

    out: dict[str, Key] = {}

    def walk(c: type, path: tuple[str, ...], prefix: str, omitting: bool, default_obj: Any) -> None:
        hints = typing.get_type_hints(c, include_extras=True)
        for f in dataclasses.fields(c):
            tp, meta = _unwrap(hints[f.name])
            if tyro.conf.Suppress in meta or any(m is tyro.conf.Suppress for m in meta):
                continue
            value = getattr(default_obj, f.name)
            if dataclasses.is_dataclass(tp):
                # tyro's OmitArgPrefixes drops the prefixes of the whole subtree below it
                omit = omitting or any(m is tyro.conf.OmitArgPrefixes for m in meta)
                walk(tp, (*path, f.name), "" if omit else f"{prefix}{f.name}.", omit, value)
                continue
            name = prefix + f.name
            if name in out:
                raise AssertionError(f"{cls.__name__}: two fields are both {name!r}")
            out[name] = Key(name, (*path, f.name), tp, value)

    walk(cls, (), "", False, cls())
    return out


def _type_name(tp: Any) -> str:
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def coerce(value: Any, tp: Any, where: str) -> Any:
    """A value read from TOML as the field's type, or ConfigError naming `where` (file and key)."""
    tp, _ = _unwrap(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and value in ("None", "none"):
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return coerce(value, arm, where)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{where} = {value!r}: expected {' or '.join(_type_name(a) for a in args)}")
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r}: expected a list of {_type_name(args[0])}")
        return [coerce(v, args[0], where) for v in value]
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{where} = {value!r}: expected {_type_name(tp)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}: expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r}: expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a path (a string)")
        return Path(value)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        for member in tp:
            if value == member.value or value == member.name:
                return member
        raise ConfigError(f"{where} = {value!r}: expected {_type_name(tp)}")
    raise ConfigError(f"{where}: a field of type {_type_name(tp)} cannot be set from a file")


def check_section(cls: type, data: dict[str, Any], where: str) -> dict[str, Any]:
    """Validate one [section] of a file against a config dataclass: known keys, values of their types.
    Returns {key: value as the field's type}."""
    keys = keys_of(cls)
    out = {}
    for name, value in _flatten(data).items():
        if name in CONTROL_KEYS or name not in keys:
            known = ", ".join(sorted(k for k in keys if k not in CONTROL_KEYS))
            raise ConfigError(f"{where}: unknown key {name!r} (known keys: {known})")
        out[name] = coerce(value, keys[name].type, f"{where} {name}")
    return out


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def read_config_file(path: Path) -> dict[str, dict[str, Any]]:
    """A user's --config file: tables [worker], [planner], [launcher] only (their keys are checked by the
    program that reads each)."""
    data = read_toml(path)
    for name, value in data.items():
        if name not in SECTIONS or not isinstance(value, dict):
            raise ConfigError(
                f"{path}: unknown key {name!r} at the top level (expected the tables "
                f"{', '.join(f'[{s}]' for s in SECTIONS)})"
            )
    return data


# ---- presets ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Preset:
    """One env id's preset: the settings of each section, and the file (and table) each came from."""

    env_id: str
    family: str
    file: str  # as shown in messages and sources: presets/ant_maze.toml
    sections: dict[str, dict[str, Any]]
    origins: dict[str, dict[str, str]]  # section -> key -> "presets/ant_maze.toml" (or with [env."ID".section])


def presets_dir() -> Path:
    override = os.environ.get(PRESETS_ENV)
    if override:
        return Path(override)
    try:
        import presets
    except ImportError:  # an editable install made before the presets package existed: the checkout's folder
        return Path(__file__).resolve().parents[1] / "presets"
    return Path(presets.__file__).parent


def _display(path: Path) -> str:
    parts = path.parts
    return "/".join(parts[-2:]) if len(parts) >= 2 else str(path)


@functools.cache
def _load_presets(directory: str) -> dict[str, Preset]:
    out: dict[str, Preset] = {}
    for path in sorted(Path(directory).glob("*.toml")):
        shown = _display(path)
        data = read_toml(path)
        for name in data:
            if name not in ("preset", "env", *SECTIONS):
                raise ConfigError(
                    f'{shown}: unknown key {name!r} at the top level (expected [preset], [env."ID"], '
                    f"{', '.join(f'[{s}]' for s in SECTIONS)})"
                )
        head = data.get("preset", {})
        for name in head:
            if name not in ("family", "env_ids"):
                raise ConfigError(f"{shown}: unknown key {name!r} in [preset] (expected family, env_ids)")
        env_ids = head.get("env_ids")
        if not isinstance(env_ids, list) or not env_ids or not all(isinstance(e, str) for e in env_ids):
            raise ConfigError(f"{shown}: [preset] env_ids must be a non-empty list of env ids")
        per_env = data.get("env", {})
        for env_id in per_env:
            if env_id not in env_ids:
                raise ConfigError(f"{shown}: [env.{env_id!r}] is for an env id not in this file's env_ids")
        for env_id in env_ids:
            if env_id in out:
                raise ConfigError(f"{shown}: env id {env_id!r} has a preset in {out[env_id].file} already")
            sections: dict[str, dict[str, Any]] = {}
            origins: dict[str, dict[str, str]] = {}
            for layer, label in ((data, shown), (per_env.get(env_id, {}), f'{shown} [env."{env_id}"]')):
                for name, table in layer.items():
                    if name not in SECTIONS:
                        if layer is data:
                            continue
                        raise ConfigError(
                            f'{shown}: unknown key {name!r} in [env."{env_id}"] (expected {", ".join(SECTIONS)})'
                        )
                    for key, value in _flatten(table).items():
                        sections.setdefault(name, {})[key] = value
                        origins.setdefault(name, {})[key] = label
            out[env_id] = Preset(env_id, str(head.get("family", path.stem)), shown, sections, origins)
    return out


def load_presets(
    is_registered: Callable[[str], bool] | None = None, checks: dict[str, type] | None = None
) -> dict[str, Preset]:
    """Every preset, by env id. `is_registered`: an env id test (the worker's env registry); a preset for an id it
    refuses is a ConfigError. `checks`: section -> config dataclass, whose keys and types the presets' values are
    checked against."""
    if os.environ.get(PRESETS_SWITCH, "").lower() == "off":
        return {}
    presets = _load_presets(str(presets_dir()))
    for preset in presets.values():
        if is_registered is not None and not is_registered(preset.env_id):
            raise ConfigError(f"{preset.file}: [preset] env_ids: {preset.env_id!r} is not a registered env id")
        for section, cls in (checks or {}).items():
            for key, value in preset.sections.get(section, {}).items():
                check_section(cls, {key: value}, f"{preset.origins[section][key]} [{section}]")
    return presets


def preset_for(env_id: str | None, **kwargs: Any) -> Preset | None:
    return load_presets(**kwargs).get(env_id) if env_id else None


# ---- resolution ---------------------------------------------------------------------------------
@dataclass
class Resolved:
    """A resolved config and where each of its keys came from (`default`, `preset presets/x.toml`, `config
    my.toml`, `flag`, or the program that set it, e.g. `hp-run`)."""

    config: Any
    sources: dict[str, str]

    def values(self) -> dict[str, Any]:
        return {
            k.name: get_path(self.config, k.path)
            for k in keys_of(type(self.config)).values()
            if k.name not in CONTROL_KEYS
        }

    def explicit(self) -> dict[str, Any]:
        """The values a file or a flag gave (not built-in defaults, not presets)."""
        return {
            k: v
            for k, v in self.values().items()
            if self.sources.get(k, DEFAULT).split(" ")[0] not in (DEFAULT, PRESET)
        }


def get_path(obj: Any, path: tuple[str, ...]) -> Any:
    for name in path:
        obj = getattr(obj, name)
    return obj


def set_path(obj: Any, path: tuple[str, ...], value: Any) -> None:
    for name in path[:-1]:
        obj = getattr(obj, name)
    setattr(obj, path[-1], value)


def flag_keys(cls: type, argv: list[str]) -> set[str]:
    """The keys a command line sets (`--warmup-episodes 50`, `--warmup_episodes=50`, `--no-progress`)."""
    keys = keys_of(cls)
    out = set()
    for arg in argv:
        if not arg.startswith("--"):
            continue
        name = arg[2:].split("=", 1)[0].replace("-", "_")
        if name in keys:
            out.add(name)
        elif name.startswith("no_") and name[3:] in keys and keys[name[3:]].type is bool:
            out.add(name[3:])
    return out


def scan_flag(argv: list[str], flag: str) -> str | None:
    """The last value of `--flag V` / `--flag=V` in argv, read before the full parse (to pick the preset)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
    return value


def layered_default(cls: type, layers: list[tuple[str, dict[str, Any]]]) -> Resolved:
    """The config every flag then applies to: built-in defaults with each layer's (checked) values over them;
    a layer is (source, {key: value}), in order."""
    config = cls()
    sources = {name: DEFAULT for name in keys_of(cls)}
    keys = keys_of(cls)
    for source, values in layers:
        for name, value in values.items():
            set_path(config, keys[name].path, value)
            sources[name] = source
    return Resolved(config, sources)


def resolve(
    cls: type,
    section: str,
    argv: list[str],
    parse: Callable[[list[str], Any], Any],
    preset: Preset | None = None,
    config_file: Path | None = None,
    file_data: dict[str, dict[str, Any]] | None = None,
) -> Resolved:
    """The one resolution order: built-in default < preset < config file < flags. `parse(argv, default)` is the
    program's own command-line parser (tyro) run over the layered default."""
    layers: list[tuple[str, dict[str, Any]]] = []
    if preset is not None:
        by_origin: dict[str, dict[str, Any]] = {}
        for key, value in preset.sections.get(section, {}).items():
            origin = preset.origins[section][key]
            where = f"{origin} [{section}]"
            by_origin.setdefault(f"{PRESET} {origin}", {}).update(check_section(cls, {key: value}, where))
        layers += list(by_origin.items())
    if config_file is not None:
        data = file_data if file_data is not None else read_config_file(config_file)
        layers.append(
            (f"{CONFIG} {config_file}", check_section(cls, data.get(section, {}), f"{config_file} [{section}]"))
        )
    base = layered_default(cls, layers)
    config = parse(argv, base.config)
    sources = dict(base.sources)
    for name in flag_keys(cls, argv):
        sources[name] = FLAG
    return Resolved(config, sources)


# ---- showing and recording what was resolved --------------------------------------------------
def plain(value: Any) -> Any:
    """A value as JSON/TOML writes it: enums by value, paths as strings."""
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def format_config(sections: dict[str, Resolved], header: str = "") -> str:
    """One line per setting: `[section] key = value    # source`."""
    lines = [header] if header else []
    for name, resolved in sections.items():
        lines.append(f"[{name}]")
        values = resolved.values()
        width = max((len(f"{k} = {json.dumps(plain(v))}") for k, v in values.items()), default=0)
        for key, value in values.items():
            text = f"{key} = {json.dumps(plain(value))}"
            lines.append(f"{text.ljust(width)}  # {resolved.sources.get(key, DEFAULT)}")
    return "\n".join(lines)


def git_state(repo: Path | None = None) -> dict[str, Any]:
    """The checkout's commit and whether it had changes (None where there is no git checkout, e.g. an image)."""
    repo = repo or Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(status.strip())}


VERSIONED = ("torch", "mujoco", "gymnasium-robotics", "gymnasium", "eclipse-zenoh", "numpy", "tyro")


def versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_record(
    program: str, sections: dict[str, Resolved], argv: list[str] | None = None, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    return {
        "program": program,
        "argv": list(sys.argv[1:] if argv is None else argv),
        "time": datetime.now(UTC).isoformat(timespec="seconds"),
        "config": {name: plain(r.values()) for name, r in sections.items()},
        "sources": {name: dict(r.sources) for name, r in sections.items()},
        **(extra or {}),
        "git": git_state(),
        "versions": versions(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
    }


def read_record(directory: Path) -> dict[str, Any] | None:
    path = Path(directory) / RECORD_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def write_record(directory: Path, record: dict[str, Any]) -> Path:
    from hp_common.atomic import atomic_write

    path = Path(directory) / RECORD_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(record, indent=2) + "\n"))


def changed_fields(
    recorded: dict[str, Any], sections: dict[str, Resolved], cosmetic: dict[str, frozenset[str]]
) -> list[str]:
    """`section.key: old -> new` for every training-shaping key whose value differs from the recorded run's
    (keys in `cosmetic[section]` may differ; a key the record lacks, from an older version, is not compared)."""
    out = []
    old_config = recorded.get("config", {})
    for name, resolved in sections.items():
        old = old_config.get(name)
        if old is None:
            continue
        for key, value in plain(resolved.values()).items():
            if key in cosmetic.get(name, frozenset()) or key not in old:
                continue
            if old[key] != value:
                out.append(f"{name}.{key}: {json.dumps(old[key])} -> {json.dumps(value)}")
    return out


def refuse_changed_resume(
    directory: Path, sections: dict[str, Resolved], cosmetic: dict[str, frozenset[str]], override: bool, program: str
) -> dict[str, Any] | None:
    """Raises ConfigError when `directory` records a run whose training-shaping settings differ from these,
    unless `override`. Returns the record found (None for a fresh directory)."""
    recorded = read_record(directory)
    if recorded is None:
        return None
    diff = changed_fields(recorded, sections, cosmetic)
    if diff and not override:
        raise ConfigError(
            f"{Path(directory) / RECORD_FILE}: this run was trained with other settings; resuming it "
            f"with these would change {len(diff)} field(s) that shape training:\n  "
            + "\n  ".join(diff)
            + f"\n{program}: run it with the recorded settings, give it another run directory, or pass "
            f"--override to resume with the new ones"
        )
    return recorded
