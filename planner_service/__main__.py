"""hp-planner: run the planner service (by default also the Zenoh router)."""

from __future__ import annotations

import logging
import signal
import sys
import threading
from pathlib import Path

import tyro

from hp_common import settings
from hp_common.accel import UnsupportedCompute, resolve_compute
from planner_service.config import PlannerServiceConfig
from planner_service.planner import TASK_SETTINGS, PlannerHyperParams, parse_task_settings
from planner_service.service import PLANNER_KEEPS_FP32, run
from protocol.zenoh_config import check_fail_open

DESCRIPTION = (
    "The Hindsight Planner service: trains from episode messages, answers subgoal queries over Zenoh (by "
    "default it is also the Zenoh router). Settings: built-in default < each task's preset (presets/*.toml) "
    "< --config FILE < flags < --task-settings (docs/presets.md)."
)

# What may differ when a checkpoint dir is reused: everything but what a task's planner learns (PlannerHyperParams),
# the per-task settings and the key prefix.
SHAPING = frozenset({*settings.keys_of(PlannerHyperParams), "task_settings", "prefix"})
COSMETIC = frozenset(k for k in settings.keys_of(PlannerServiceConfig) if k not in SHAPING)


def main_config(config: PlannerServiceConfig, resolved: settings.Resolved | None = None) -> None:
    logging.basicConfig(
        level=getattr(logging, config.log_level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if config.checkpoint_dir is not None:
        record_checkpoint_dir(
            Path(config.checkpoint_dir),
            resolved or settings.Resolved(config, {k: "python" for k in settings.keys_of(PlannerServiceConfig)}),
        )
    stop = threading.Event()

    def _stop(signum, frame):
        logging.getLogger("hp.planner").info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    run(config, stop)


def record_checkpoint_dir(directory: Path, resolved: settings.Resolved) -> None:
    """Refuse a checkpoint dir trained with other training-shaping settings (unless --override), then record these."""
    config = resolved.config
    tasks = settings.plain(config.task_presets)
    recorded = settings.refuse_changed_resume(
        directory, {"planner": resolved}, {"planner": COSMETIC}, config.override, "hp-planner"
    )
    if recorded is not None and not config.override:
        old = recorded.get("task_presets")
        changed = sorted(t for t in {*tasks, *(old or {})} if old is not None and old.get(t) != tasks.get(t))
        if changed:
            raise settings.ConfigError(
                f"{directory / settings.RECORD_FILE}: the presets of {', '.join(changed)} changed since this checkpoint "
                f"dir was trained ({', '.join(f'{t}: {old.get(t)} -> {tasks.get(t)}' for t in changed)}); pass "
                f"--override to go on with the new ones"
            )
    settings.write_record(
        directory, settings.run_record("hp-planner", {"planner": resolved}, extra={"task_presets": tasks})
    )


def _tyro_parse(argv: list[str], default: PlannerServiceConfig) -> PlannerServiceConfig:
    return tyro.cli(
        PlannerServiceConfig,
        args=argv,
        default=default,
        prog="hp-planner",
        config=(tyro.conf.EnumChoicesFromValues,),
        description=DESCRIPTION,
    )


def task_presets(resolved: settings.Resolved, presets: dict[str, settings.Preset]) -> dict[str, dict]:
    """Per task with a preset: its [planner] values for the keys neither a file nor a flag set. Raises ConfigError for
    a preset key a task cannot have on its own (only --task-settings' fields can)."""
    out: dict[str, dict] = {}
    keys = settings.keys_of(PlannerServiceConfig)
    for env_id, preset in presets.items():
        values = {}
        for key, value in preset.sections.get("planner", {}).items():
            where = f"{preset.origins['planner'][key]} [planner]"
            if key not in TASK_SETTINGS:
                raise settings.ConfigError(
                    f"{where}: {key!r} cannot be set per task (a preset's planner keys: {', '.join(TASK_SETTINGS)})"
                )
            checked = settings.coerce(value, keys[key].type, f"{where} {key}")
            if resolved.sources.get(key) == settings.DEFAULT:
                values[key] = checked
        if values:
            out[env_id] = values
    return out


def resolve_args(
    argv: list[str], file_data: dict | None = None, config_file: Path | None = None, env: str | None = None
) -> settings.Resolved:
    """The service's settings: built-in default < --config < flags, and per task its preset where neither set a key.
    `env`: the one task a launcher runs, whose preset is then a layer of the service's own settings (hp-run)."""
    if config_file is None and (path := settings.scan_flag(argv, "--config")) is not None:
        config_file = Path(path)
        file_data = settings.read_config_file(config_file)
    presets = settings.load_presets(checks={"planner": PlannerServiceConfig})
    resolved = settings.resolve(
        PlannerServiceConfig, "planner", argv, _tyro_parse, presets.get(env) if env else None, config_file, file_data
    )
    try:
        parse_task_settings(resolved.config.task_settings)
        check_fail_open(resolved.config.zenoh)  # a fail-open fabric is refused before anything starts
        # refused here, with one line, before anything starts
        resolve_compute(resolved.config.device, resolved.config.precision, auto_bf16=PLANNER_KEEPS_FP32)
    except (ValueError, UnsupportedCompute) as exc:
        raise settings.ConfigError(str(exc)) from None
    # The planner does not import the worker's env registry; hp-run and hp-worker check the presets' env ids.
    resolved.config.task_presets = task_presets(resolved, presets)
    return resolved


def format_planner_config(resolved: settings.Resolved, header: str) -> str:
    lines = [
        settings.format_config({"planner": resolved}, header),
        "# each task's preset, where no file or flag set the key:",
    ]
    presets = settings.load_presets()
    for task, values in resolved.config.task_presets.items():
        origin = sorted({presets[task].origins["planner"][k] for k in values})
        shown = ", ".join(f"{k}={settings.plain(v)}" for k, v in values.items())
        lines.append(f"# {task}: {shown}  # preset {', '.join(origin)}")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> PlannerServiceConfig:
    return _resolve_or_exit(sys.argv[1:] if argv is None else argv).config


def _resolve_or_exit(argv: list[str]) -> settings.Resolved:
    try:
        return resolve_args(argv)
    except settings.ConfigError as exc:
        print(f"hp-planner: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    resolved = _resolve_or_exit(argv)
    if resolved.config.print_config:
        print(format_planner_config(resolved, f"# hp-planner {' '.join(argv)}"))
        return
    try:
        main_config(resolved.config, resolved)
    except settings.ConfigError as exc:
        print(f"hp-planner: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
