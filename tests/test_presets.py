"""Presets (presets/*.toml) and the one resolution order: built-in default < the env id's preset < --config FILE <
flags. What the measurements of docs/results.md taught is what `hp-run --env ID` runs, every program shows where
each setting came from, bad files stop everything with exit code 2, the Makefile, compose and the three programs
agree, and a run dir records what it ran and refuses to resume with other training-shaping settings."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from agent_worker.__main__ import COSMETIC as WORKER_COSMETIC
from agent_worker.__main__ import main as worker_main
from agent_worker.__main__ import resolve_args as resolve_worker
from agent_worker.config import WorkerConfig
from agent_worker.metrics import read_metrics
from hp_common import settings
from launcher.hp_run import PLANNER_OWNED, WORKER_OWNED, cli, resolve_run
from planner_service.__main__ import main as planner_main
from planner_service.__main__ import record_checkpoint_dir
from planner_service.__main__ import resolve_args as resolve_planner
from planner_service.planner import PlannerHyperParams

ROOT = Path(__file__).resolve().parents[1]
PRESETS = sorted((ROOT / "presets").glob("*.toml"))
PLANNER_KEYS = [k for k in settings.keys_of(PlannerHyperParams) if k != "seed"]


def sourced(resolved: settings.Resolved) -> dict[str, tuple[object, str]]:
    return {k: (settings.plain(v), resolved.sources[k]) for k, v in resolved.values().items()}


def exit_code_and_stderr(fn, argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    return exc.value.code, capsys.readouterr().err


# ---- the presets hold what was measured ------------------------------------------------------------
def test_hp_run_ant_maze_u_prints_the_settings_that_learnt_in_section_7_from_its_preset():
    proc = subprocess.run(
        [sys.executable, "-m", "launcher", "--env", "AntMazeU-v5", "--print-config"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    shown: dict[tuple[str, str], tuple[str, str]] = {}
    section = ""
    for line in proc.stdout.splitlines():
        if m := re.fullmatch(r"\[(\w+)\]", line):
            section = m.group(1)
        elif m := re.fullmatch(r"(\w+) = (.*?)\s+# (.*)", line):
            shown[section, m.group(1)] = (m.group(2), m.group(3))
    preset = "preset presets/ant_maze.toml"
    assert shown["worker", "gamma"] == ("0.98", preset)
    assert shown["worker", "ant_gear"] == ("60.0", preset)
    assert shown["worker", "target_every"] == ("1", preset)  # the mazes' target schedule
    assert shown["planner", "strategy"] == ('"route"', preset)
    assert shown["planner", "warmup_episodes"] == ("50", preset)
    assert shown["worker", "planner"] == ('"on"', "hp-run")
    assert shown["launcher", "workers"] == ("2", "default")
    assert shown["worker", "hidden"] == ("256", "default")


def test_point_maze_g_gets_gamma_0_98_and_route_sample_and_u_keeps_the_gamma_it_was_measured_with():
    g = resolve_run(["--env", "PointMazeG-v3"])
    assert sourced(g.worker)["gamma"] == (0.98, 'preset presets/point_maze.toml [env."PointMazeG-v3"]')
    assert sourced(g.planner)["strategy"] == ("route", "preset presets/point_maze.toml")
    assert (g.run.workers, g.worker.config.epochs, g.worker.config.cycles) == (1, 40, 10)
    u = resolve_run(["--env", "PointMazeU-v3"])
    assert sourced(u.worker)["gamma"] == (None, "default") and u.worker.config.epochs == 15


def test_each_family_gets_its_measured_planner_settings():
    fetch, hand, pick = (
        resolve_run(["--env", e]) for e in ("FetchPush-v4", "HandManipulateBlockRotateZ-v1", "FetchPickAndPlace-v4")
    )
    assert (fetch.planner.config.planner.warmup_episodes, fetch.planner.config.planner.strategy.value) == (50, "route")
    assert (hand.planner.config.planner.k, hand.planner.config.planner.strategy.value) == (2, "time")
    assert pick.planner.sources["strategy"] == 'preset presets/fetch.toml [env."FetchPickAndPlace-v4"]'
    assert pick.planner.config.planner.strategy.value == "time"
    # A flag beats the preset.
    assert resolve_run(["--env", "AntMazeU-v5", "--worker.gamma", "0.99"]).worker.config.ddpg.gamma == 0.99


def test_every_preset_value_names_the_section_of_docs_results_that_measured_it():
    sections = set(re.findall(r"^## (.+)$", (ROOT / "docs" / "results.md").read_text(), re.MULTILINE))
    for path in PRESETS:
        comment: list[str] = []  # the comment block over a run of values
        table, after_value, checked = "", False, 0
        for n, line in enumerate(path.read_text().splitlines(), 1):
            stripped = line.strip()
            if stripped.startswith("#"):
                comment = [*([] if after_value else comment), stripped]
                after_value = False
            elif stripped.startswith("["):
                table, comment, after_value = stripped, [], False
            elif "=" in stripped and table != "[preset]" and not stripped.startswith(("env_ids", "family", '"')):
                named = re.findall(r'[Ss]ections? "([^"]+)"', " ".join(comment))
                assert named and set(named) <= sections, f"{path.name}:{n}: {stripped!r} names no section of results.md"
                after_value, checked = True, checked + 1
            elif not stripped:
                comment, after_value = [], False
        assert checked, f"{path.name}: no values"


def test_the_presets_are_valid_for_every_program_and_each_env_id_has_one_family():
    from agent_worker.__main__ import env_is_registered
    from launcher.hp_run import LauncherConfig
    from planner_service.config import PlannerServiceConfig

    presets = settings.load_presets(
        env_is_registered, {"launcher": LauncherConfig, "worker": WorkerConfig, "planner": PlannerServiceConfig}
    )
    families = {p.family for p in presets.values()}
    assert families == {"Fetch", "Restricted push", "Hand", "PointMaze", "AntMaze"}
    for env_id in (
        "FetchReach-v4",
        "RestrictedFetchPush-v4",
        "HandManipulateEggFull-v1",
        "PointMazeU-v3",
        "AntMazeG-v5",
    ):
        assert env_id in presets


# ---- bad files: a clear error, exit code 2, before anything starts --------------------------------------
def test_an_unknown_key_in_a_config_file_exits_2_naming_the_key_and_the_file(tmp_path, capsys):
    bad = tmp_path / "my.toml"
    bad.write_text("[worker]\nhiden = 64\n")
    code, err = exit_code_and_stderr(cli, ["--env", "FetchReach-v4", "--config", str(bad)], capsys)
    assert code == 2 and "'hiden'" in err and str(bad) in err and "[worker]" in err
    code, err = exit_code_and_stderr(worker_main, ["--env", "FetchReach-v4", "--config", str(bad)], capsys)
    assert code == 2 and "'hiden'" in err and str(bad) in err
    bad.write_text("[trainer]\nlr = 1\n")
    code, err = exit_code_and_stderr(planner_main, ["--config", str(bad)], capsys)
    assert code == 2 and "'trainer'" in err and str(bad) in err


def test_a_value_of_the_wrong_type_exits_2_naming_the_key_and_the_file(tmp_path, capsys):
    bad = tmp_path / "my.toml"
    bad.write_text('[planner]\nwarmup_episodes = "fifty"\n')
    code, err = exit_code_and_stderr(cli, ["--env", "FetchReach-v4", "--config", str(bad)], capsys)
    assert code == 2 and "warmup_episodes" in err and str(bad) in err and "integer" in err
    code, err = exit_code_and_stderr(planner_main, ["--config", str(bad)], capsys)
    assert code == 2 and "warmup_episodes" in err and str(bad) in err
    bad.write_text('[worker]\ngoal_strategy = "past"\n')
    code, err = exit_code_and_stderr(worker_main, ["--config", str(bad)], capsys)
    assert code == 2 and "goal_strategy" in err and "'future'" in err


def test_a_flag_beats_the_file_and_the_file_beats_the_preset(tmp_path):
    mine = tmp_path / "my.toml"
    mine.write_text(
        "[worker]\ngamma = 0.9\ntest_episodes = 3\n[planner]\nwarmup_episodes = 7\n[launcher]\nworkers = 3\n"
    )
    c = resolve_run(["--env", "AntMazeU-v5", "--config", str(mine), "--warmup-episodes", "9"])
    assert sourced(c.worker)["gamma"] == (0.9, f"config {mine}")  # over the preset's 0.98
    assert sourced(c.worker)["ant_gear"] == (60.0, "preset presets/ant_maze.toml")
    assert sourced(c.planner)["warmup_episodes"] == (9, "flag")
    assert sourced(c.launcher)["workers"] == (3, f"config {mine}")
    # The planner a launcher starts is told only what a file or flag set; it finds the preset itself.
    from launcher.hp_run import planner_command, worker_command

    planner = resolve_planner(planner_command(c, "tcp/127.0.0.1:1", tmp_path)[3:])
    assert planner.config.planner.warmup_episodes == 9 and planner.sources["warmup_episodes"] == "flag"
    assert settings.plain(planner.config.task_presets["AntMazeU-v5"]) == {"strategy": "route"}
    worker = resolve_worker(worker_command(c, 1, "tcp/127.0.0.1:1", tmp_path, 2)[3:])
    assert (worker.config.ddpg.gamma, worker.config.ant_gear, worker.config.seed) == (0.9, 60.0, 1)


def test_hp_run_refuses_what_it_sets_itself(tmp_path, capsys):
    code, err = exit_code_and_stderr(cli, ["--env", "FetchReach-v4", "--worker.run-dir", str(tmp_path)], capsys)
    assert code == 2 and "run_dir" in err and "hp-run sets it" in err


def test_a_preset_for_an_env_id_that_is_not_registered_exits_2_naming_it_and_the_file(tmp_path, monkeypatch, capsys):
    for path in PRESETS:
        shutil.copy(path, tmp_path / path.name)
    (tmp_path / "fly.toml").write_text(
        '[preset]\nfamily = "Fly"\nenv_ids = ["FetchFly-v4"]\n[planner]\n# Section 5\nwarmup_episodes = 50\n'
    )
    monkeypatch.setenv(settings.PRESETS_ENV, str(tmp_path))
    code, err = exit_code_and_stderr(cli, ["--env", "FetchReach-v4", "--print-config"], capsys)
    assert code == 2 and "'FetchFly-v4'" in err and "fly.toml" in err and "not a registered env id" in err
    code, err = exit_code_and_stderr(worker_main, ["--env", "FetchReach-v4", "--print-config"], capsys)
    assert code == 2 and "'FetchFly-v4'" in err
    other = tmp_path / "other"  # (presets are read once per folder and process)
    shutil.copytree(tmp_path, other, ignore=shutil.ignore_patterns("other"))
    (other / "fly.toml").write_text('[preset]\nfamily = "Fly"\nenv_ids = ["FetchReachDense-v4"]\n[worker]\ngama = 1\n')
    monkeypatch.setenv(settings.PRESETS_ENV, str(other))
    code, err = exit_code_and_stderr(cli, ["--env", "FetchReach-v4", "--print-config"], capsys)
    assert code == 2 and "fly.toml" in err and "'gama'" in err


# ---- one set of defaults -----------------------------------------------------------------------------
def make_run_argv(*variables: str) -> list[str]:
    """The hp-run argv `make run` runs (make -n: printed, not run)."""
    if shutil.which("make") is None:
        pytest.skip("no make here")
    out = subprocess.run(["make", "-n", "run", *variables], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    line = next(line for line in out.splitlines() if "hp-run" in line)
    argv = shlex.split(line)
    return argv[next(i for i, a in enumerate(argv) if a.endswith("hp-run")) + 1 :]


def values(c) -> dict[str, dict]:
    return {name: settings.plain(r.values()) for name, r in c.sections.items()}


def test_make_run_runs_hp_runs_own_defaults_and_each_envs_preset():
    default_env = WorkerConfig.env
    assert make_run_argv() == ["--env", default_env]
    assert values(resolve_run(make_run_argv())) == values(resolve_run([]))
    maze = resolve_run(make_run_argv("ENV=PointMazeG-v3"))
    assert values(maze) == values(resolve_run(["--env", "PointMazeG-v3"]))
    assert sourced(maze.worker)["gamma"][0] == 0.98 and maze.planner.config.planner.strategy.value == "route"
    assert resolve_run(make_run_argv("WARMUP=20")).planner.config.planner.warmup_episodes == 20


def compose_argv(service: str) -> list[str]:
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    argv = [
        re.sub(r"\$\{(\w+):-([^}]*)\}", lambda m: m.group(2), str(a)) for a in compose["services"][service]["command"]
    ]
    return argv[argv.index("-m") + 2 :] if service.startswith("agent") else argv[1:]


def compose_env() -> str:
    text = (ROOT / "docker-compose.yml").read_text()
    return re.search(r"\$\{HP_ENV:-([^}]+)\}", text).group(1)


def effective_planner(resolved: settings.Resolved, task: str) -> dict:
    """A task's planner settings in a service: its own, with the task's preset over the keys no file or flag set."""
    own = {k: settings.plain(v) for k, v in resolved.values().items() if k in PLANNER_KEYS}
    return {**own, **settings.plain(resolved.config.task_presets.get(task, {}))}


def test_compose_hp_run_hp_worker_and_hp_planner_agree_with_the_preset_of_compose_env():
    env = compose_env()
    assert env == WorkerConfig.env
    run = resolve_run(["--env", env])
    run_worker = settings.plain(run.worker.values())
    run_planner = {k: v for k, v in settings.plain(run.planner.values()).items() if k in PLANNER_KEYS}
    shaping = [k for k in run_worker if k not in WORKER_OWNED and k not in WORKER_COSMETIC]
    # compose's agent and planner, their HP_* defaults read as the programs read them
    agent = settings.plain(resolve_worker(compose_argv("agent-0")).values())
    assert {k: agent[k] for k in shaping} == {k: run_worker[k] for k in shaping}
    compose_planner = resolve_planner(compose_argv("planner"))
    assert effective_planner(compose_planner, env) == run_planner
    assert compose_planner.config.trainer_priority == run.planner.config.trainer_priority == "normal"
    # the programs on their own, with the same env
    lone = settings.plain(resolve_worker(["--env", env]).values())
    assert {k: lone[k] for k in shaping if k != "planner"} == {k: run_worker[k] for k in shaping if k != "planner"}
    assert effective_planner(resolve_planner([]), env) == run_planner
    assert run_planner["warmup_episodes"] == 50 and run_planner["strategy"] == "route"  # presets/fetch.toml
    assert not set(PLANNER_KEYS) & PLANNER_OWNED


# ---- what a run dir records, and resuming it --------------------------------------------------------
TINY_WORKER = "--updates 2 --batch-size 16 --buffer-size 2000 --test-episodes 1 --rollouts 1 --no-tensorboard"


def hp_run(*argv: str, timeout: int = 400) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "launcher", "--port", "0", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=timeout,
        check=False,
    )


def check_record(directory: Path, program: str) -> dict:
    record = json.loads((directory / settings.RECORD_FILE).read_text())
    assert record["program"] == program
    assert set(record["versions"]) >= {"python", "torch", "mujoco", "gymnasium-robotics", "eclipse-zenoh", "numpy"}
    assert all(
        record["versions"][k] for k in ("python", "torch", "mujoco", "gymnasium-robotics", "eclipse-zenoh", "numpy")
    )
    assert record["cpu"] and set(record["git"]) == {"commit", "dirty"}
    if (ROOT / ".git").exists():
        assert re.fullmatch(r"[0-9a-f]{40}", record["git"]["commit"]) and isinstance(record["git"]["dirty"], bool)
    return record


@pytest.mark.timeout(900)
def test_a_run_dir_records_what_it_ran_and_refuses_to_resume_with_another_hidden(tmp_path, capsys):
    run_dir = tmp_path / "run"
    first = hp_run(
        "--env",
        "FetchReach-v4",
        "--workers",
        "1",
        "--planner",
        "off",
        "--epochs",
        "1",
        "--cycles",
        "1",
        "--run-dir",
        str(run_dir),
        f"--worker-args={TINY_WORKER}",
        "--worker.hidden",
        "16",
    )
    assert first.returncode == 0, first.stdout[-3000:]
    record = check_record(run_dir, "hp-run")
    assert set(record["config"]) == {"launcher", "worker", "planner"}
    assert record["config"]["worker"]["hidden"] == 16 and record["sources"]["worker"]["hidden"] == "flag"
    assert record["config"]["planner"]["warmup_episodes"] == 50
    assert record["sources"]["planner"]["warmup_episodes"] == "preset presets/fetch.toml"
    worker = check_record(run_dir / "worker-0", "hp-worker")
    assert worker["config"]["worker"]["hidden"] == 16 and worker["config"]["worker"]["run_dir"] == str(
        run_dir / "worker-0"
    )

    # Refused before any process starts (so run in this process): the field, its old and new value, the way out.
    code, err = exit_code_and_stderr(
        cli,
        [
            "--env",
            "FetchReach-v4",
            "--workers",
            "1",
            "--planner",
            "off",
            "--epochs",
            "2",
            "--cycles",
            "1",
            "--port",
            "0",
            "--run-dir",
            str(run_dir),
            f"--worker-args={TINY_WORKER}",
            "--worker.hidden",
            "32",
        ],
        capsys,
    )
    assert code == 2 and "worker.hidden: 16 -> 32" in err and "--override" in err
    assert "worker.epochs" not in err  # more epochs is what a resume is for
    assert len(read_metrics(run_dir / "worker-0" / "metrics.jsonl")) == 1  # nothing ran

    more = hp_run(
        "--env",
        "FetchReach-v4",
        "--workers",
        "1",
        "--planner",
        "off",
        "--epochs",
        "2",
        "--cycles",
        "1",
        "--run-dir",
        str(run_dir),
        f"--worker-args={TINY_WORKER}",
        "--worker.hidden",
        "16",
    )
    assert more.returncode == 0, more.stdout[-3000:]  # the same settings and more epochs resume
    assert [r["epoch"] for r in read_metrics(run_dir / "worker-0" / "metrics.jsonl")] == [0, 1]


def test_hp_worker_refuses_a_checkpoint_trained_with_another_hidden_unless_override(tmp_path):
    from agent_worker.__main__ import run

    base = [
        "--env",
        "FetchReach-v4",
        "--epochs",
        "1",
        "--cycles",
        "1",
        "--run-dir",
        str(tmp_path),
        "--no-progress",
        *TINY_WORKER.split(),
        "--hidden",
        "16",
    ]
    first = resolve_worker(base)
    run(first.config, first)
    check_record(tmp_path, "hp-worker")
    changed = resolve_worker([*base, "--epochs", "2", "--hidden", "32"])
    with pytest.raises(settings.ConfigError, match=r"worker.hidden: 16 -> 32"):
        run(changed.config, changed)
    forced = resolve_worker([*base, "--epochs", "2", "--batch-size", "8", "--override"])
    assert len(run(forced.config, forced)) == 1  # resumed at epoch 1 with the new batch size


def test_hp_planner_records_its_checkpoint_dir_and_refuses_another_hidden_size(tmp_path):
    first = resolve_planner(["--checkpoint-dir", str(tmp_path)])
    record_checkpoint_dir(tmp_path, first)
    record = check_record(tmp_path, "hp-planner")
    assert record["task_presets"]["AntMazeU-v5"] == {"strategy": "route", "warmup_episodes": 50}
    record_checkpoint_dir(tmp_path, resolve_planner(["--checkpoint-dir", str(tmp_path), "--log-level", "DEBUG"]))
    with pytest.raises(settings.ConfigError, match=r"planner.hidden_size: 64 -> 32"):
        record_checkpoint_dir(tmp_path, resolve_planner(["--checkpoint-dir", str(tmp_path), "--hidden-size", "32"]))
    record_checkpoint_dir(
        tmp_path, resolve_planner(["--checkpoint-dir", str(tmp_path), "--hidden-size", "32", "--override"])
    )
    assert json.loads((tmp_path / settings.RECORD_FILE).read_text())["config"]["planner"]["hidden_size"] == 32


# ---- one short real run per family, from its preset ---------------------------------------------------
FAMILY_RUNS = {
    "FetchReach-v4": "presets/fetch.toml",
    "PointMazeU-v3": "presets/point_maze.toml",
    "HandManipulateBlockRotateZ-v1": "presets/hand.toml",
    "AntMazeU-v5": "presets/ant_maze.toml",
}


@pytest.mark.timeout(900)
@pytest.mark.parametrize(
    "env", [pytest.param(env, marks=[] if env == "AntMazeU-v5" else [pytest.mark.slow]) for env in FAMILY_RUNS]
)
def test_one_short_run_per_family_starts_from_its_preset(env, tmp_path):
    """hp-run --env ID with only the run's length made tiny (1 epoch of 1 cycle, 1 test episode, 2 updates): the
    planner, the workers and the preset's values reach every process, and the run ends cleanly. 86-115 s each on
    a loaded 2-core VM: AntMaze U (gamma, gear, targets, route-sample, a group of 2) stays in the default suite,
    the other three are marked slow (make test-all)."""
    proc = hp_run(
        "--env",
        env,
        "--epochs",
        "1",
        "--cycles",
        "1",
        "--run-dir",
        str(tmp_path),
        "--worker.test-episodes",
        "1",
        "--worker.updates",
        "2",
        "--worker.no-tensorboard",
    )
    assert proc.returncode == 0, proc.stdout[-3000:]
    preset = tomllib.loads((ROOT / FAMILY_RUNS[env]).read_text())
    record = check_record(tmp_path, "hp-run")
    workers = record["config"]["launcher"]["workers"]
    assert workers == preset.get("launcher", {}).get("workers", 2)
    for i in range(workers):
        rows = read_metrics(tmp_path / f"worker-{i}" / "metrics.jsonl")
        assert len(rows) == 1 and rows[0]["epoch"] == 0
        worker = check_record(tmp_path / f"worker-{i}", "hp-worker")
        for key, value in preset.get("worker", {}).items():
            if key not in ("epochs", "cycles", "test_episodes", "updates"):  # what the test makes tiny
                assert worker["config"]["worker"][key] == value, (key, worker["sources"]["worker"][key])
                assert worker["sources"]["worker"][key].startswith("preset " + FAMILY_RUNS[env])
    planner = check_record(tmp_path / "planner", "hp-planner")
    assert planner["task_presets"][env] == preset["planner"]
    assert f"new task {env}:" in (tmp_path / "planner" / "planner.log").read_text()


def test_hp_presets_off_leaves_the_built_in_defaults_for_the_benchmarks(monkeypatch):
    """bench/experiments.py and bench_group.py run hp-run with HP_PRESETS=off: their recorded commands name every
    setting they vary, and a preset must not change what such a command ran."""
    monkeypatch.setenv(settings.PRESETS_SWITCH, "off")
    c = resolve_run(["--env", "AntMazeU-v5"])
    assert (c.worker.config.ddpg.gamma, c.worker.config.ant_gear, c.planner.config.planner.warmup_episodes) == (
        None,
        None,
        500,
    )
    assert resolve_planner([]).config.task_presets == {}


def test_each_flags_help_is_one_or_two_lines_with_no_measurement_in_it():
    """--help says what a flag does; what was measured lives in docs/results.md (and the presets point there)."""
    import ast

    classes = {
        "agent_worker/config.py": "WorkerConfig",
        "agent_worker/ddpg.py": "DDPGHyperParams",
        "planner_service/config.py": "PlannerServiceConfig",
        "planner_service/planner.py": "PlannerHyperParams",
        "launcher/hp_run.py": "LauncherConfig",
    }
    checked = 0
    for path, name in classes.items():
        cls = next(
            n for n in ast.parse((ROOT / path).read_text()).body if isinstance(n, ast.ClassDef) and n.name == name
        )
        for field, doc in zip(cls.body, cls.body[1:]):
            if isinstance(field, ast.AnnAssign) and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant):
                text = doc.value.value
                assert text.count("\n") <= 1, f"{path} {name}.{field.target.id}: {text.count(chr(10)) + 1} lines"
                assert not re.search(r"\d+ of \d+|\d %|seeds?:|\d+-\d+ (mean|test)", text), (
                    f"{name}.{field.target.id}: {text}"
                )
                checked += 1
    assert checked > 80
