"""The command line a user meets: one option table behind `run`, the roles, the
scenario's [run] section, run-config.json and the summary; one-line errors with exit code 2;
run directories; a model directory as the run's source; Ctrl-C; the monitor that finds a local
run with no options, in an 80×24 pseudo-terminal.

Subprocess tests use ``--transport inproc`` where the bus is not the point; the one Zenoh run
uses loopback only (the launcher's router on a free 127.0.0.1 port, multicast scouting off)
and every process it starts is stopped by pid with a timeout.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from harness import reaped, stop, unique_ns
from launch import build_parser
from launcher.config import (ConfigError, RunConfig, config_from_args, load_run_config, options,
                             write_run_config)

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--transport", "inproc", "--estimator", "truth", "--quiet"]


def cli(*args, env=None, timeout=180):
    return subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env=env)


def one_line_error(proc, *needles):
    """Exit code 2, exactly one line on stderr (no traceback), naming every needle."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------- the option table

def test_every_option_is_an_option_of_run_and_of_every_role():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    flags = {command: {s for a in sub[command]._actions for s in a.option_strings}
             for command in ("run", "plant", "coordinator", "agent")}
    for command in flags:
        for opt in options():
            assert opt.flags[0] in flags[command], (command, opt.name)
    # a role takes nothing that run does not, but its process wiring
    wiring = {"--id", "--run-config", "--parent-pid", "--offline-cache"}
    for role in ("plant", "coordinator", "agent"):
        assert flags[role] - wiring <= flags["run"], flags[role] - wiring - flags["run"]
    # the options the roles used to own are run options now, and run passes them on
    argv = ["run", "--on-coordinator-loss", "ramp", "--step-budget", "0.004",
            "--iteration-deadline", "2.5", "--ready-timeout", "90", "--idle-timeout", "30",
            "--qu", "1e12", "--qv", "2e7", "--r", "0.5", "--plant-substeps", "4", "--ts", "0.01"]
    cfg = config_from_args(parser.parse_args(argv))
    assert (cfg.on_coordinator_loss, cfg.step_budget, cfg.iteration_deadline,
            cfg.ready_timeout, cfg.idle_timeout) == ("ramp", 0.004, 2.5, 90.0, 30.0)
    assert (cfg.qu, cfg.qv, cfg.r, cfg.plant_substeps, cfg.ts) == (1e12, 2e7, 0.5, 4, 0.01)
    assert cfg.transport == "zenoh"                       # the command line's default


def test_run_config_json_and_summary_config_come_from_the_table(tmp_path):
    cfg = RunConfig(steps=7, kill=("2@3",), restart=("2@5",), omega=0.5, qv=3e7)
    write_run_config(cfg, tmp_path / "run-config.json")
    d = json.loads((tmp_path / "run-config.json").read_text())
    assert set(d) == {o.name for o in options()}
    assert d["kill"] == ["2@3"] and d["horizon"] is None
    assert load_run_config(tmp_path / "run-config.json") == cfg
    d["bogus"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match="bogus: unknown run option"):
        load_run_config(tmp_path / "bad.json")
    assert set(cfg.as_dict()) == {o.name for o in options()}
    assert d["horizon"] is None                                # the default that depends
    assert cfg.as_dict()["horizon"] == cfg.resolved_horizon > 0  # ... resolved in the summary


@pytest.mark.parametrize("kw, needle", [
    (dict(policy="bogus"), "--policy"), (dict(steps=0), "--steps"),
    (dict(controller="mpc"), "--controller"), (dict(omega=1.5), "--omega"),
    (dict(plant_substeps=0), "--plant-substeps"), (dict(qv=-1.0), "--qv"),
    (dict(noise=float("nan")), "--noise"), (dict(level="x"), "--level"),
    (dict(kill=("9@3",)), "--kill"), (dict(steps="5"), "--steps"),
    (dict(on_coordinator_loss="crash"), "--on-coordinator-loss"),
    (dict(agents=7), "--agents 7"), (dict(scenario="no-such-scenario"), "--scenario"),
])
def test_bad_values_fail_at_construction(kw, needle):
    with pytest.raises(ConfigError, match=re.escape(needle)):
        RunConfig(**kw)


def test_agents_follow_the_scenario_and_a_wrong_count_says_why():
    assert RunConfig().agents == 6
    assert RunConfig(scenario="paper12").agents == 12
    assert RunConfig(scenario="paper24").agents == 24
    with pytest.raises(ConfigError) as e7:
        RunConfig(agents=7)
    with pytest.raises(ConfigError) as e12:
        RunConfig(agents=12)
    assert "--agents 7" in str(e7.value) and "no built-in scenario has 7" in str(e7.value)
    assert "--agents 12" in str(e12.value) and "paper12 has 12" in str(e12.value)
    assert "leave --agents out" in str(e12.value)


def scenario_with(tmp_path, run_section: str) -> Path:
    text = (ROOT / "scenarios" / "paper.toml").read_text() + "\n[run]\n" + run_section + "\n"
    path = tmp_path / "mine.toml"
    path.write_text(text)
    return path


def test_scenario_run_section_sets_defaults_below_the_command_line(tmp_path):
    path = scenario_with(tmp_path, 'steps = 7\npmax = 3\nestimator = "truth"\nkill = ["2@4"]')
    parse = build_parser().parse_args
    cfg = config_from_args(parse(["run", "--scenario", str(path)]))
    assert (cfg.steps, cfg.pmax, cfg.estimator, cfg.kill[0].agent) == (7, 3, "truth", 2)
    cfg = config_from_args(parse(["run", "--scenario", str(path), "--steps", "9"]))
    assert cfg.steps == 9 and cfg.pmax == 3
    bad = scenario_with(tmp_path, "stepz = 7")
    with pytest.raises(ConfigError, match=r"mine.toml: run.stepz: unknown run option"):
        config_from_args(parse(["run", "--scenario", str(bad)]))
    bad = scenario_with(tmp_path, 'policy = "bogus"')
    with pytest.raises(ConfigError, match=r"mine.toml: run.policy: must be one of zero, hold"):
        config_from_args(parse(["run", "--scenario", str(bad)]))


# --------------------------------------------------------------------- commands and errors

def test_bare_options_mean_run_and_help_says_so(tmp_path):
    proc = cli("--help")
    assert proc.returncode == 0
    assert "With no COMMAND, launch.py runs `run` (the main job" in " ".join(proc.stdout.split())
    out = tmp_path / "r"
    proc = cli("--steps", "2", *FAST, "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 2 and s["agents"] == 6 and s["config"]["steps"] == 2


def test_the_installed_program_says_its_own_name(tmp_path):
    """The console script `reflector-dmpc` (sys.argv[0]) names itself in help and messages."""
    code = ("import sys; sys.argv[0] = '/usr/local/bin/reflector-dmpc'; import launch; "
            "sys.exit(launch.main(sys.argv[1:]))")
    for args, needle in ((("run", "--agents", "7", "--transport", "inproc", "--quiet"),
                          "reflector-dmpc run: error: --agents 7"),
                         (("experiment", "table3", "--steps", "0", "--out", str(tmp_path)),
                          "reflector-dmpc experiment: error"),
                         (("--help",), "With no COMMAND, reflector-dmpc runs `run`")):
        proc = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)
        text = " ".join((proc.stdout + proc.stderr).split())
        assert needle in text and "launch.py" not in text.replace("launch.py run --help", ""), text


def test_progress_lines_show_the_startup_when_piped(tmp_path):
    proc = cli("run", "--steps", "2", "--transport", "inproc", "--estimator", "truth",
               "--out", str(tmp_path / "r"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    err = proc.stderr
    assert "building the FE model (paper)" in err and "offline matrices for 6 agents" in err
    assert f"run directory {tmp_path / 'r'}" in err and "step    2/2" in err


def test_errors_are_one_line_with_exit_code_2(tmp_path):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text((ROOT / "scenarios" / "paper.toml").read_text()
                        .replace("divisions = 16", "divisions = 1"))
    bad_zenoh = tmp_path / "zenoh.json5"
    bad_zenoh.write_text("{ this is not json5 ::")
    cases = [  # (command line, what its one line must name)
        (("run", "--steps", "0"), ("--steps", "≥ 1")),
        (("--policy", "bogus"), ("--policy", "zero, hold")),
        (("run", "--agents", "7", *FAST), ("--agents 7", "has 6")),
        (("run", "--agents", "3", "--scenario", "paper12", *FAST),
         ("--agents 3", "'paper12' has 12")),
        (("run", "--scenario", "nope", *FAST), ("no such scenario 'nope'",)),
        (("run", "--scenario", str(bad_toml), *FAST), ("mesh.divisions", ">= 2")),
        (("run", "--zenoh-config", str(bad_zenoh), "--steps", "2", "--quiet", "--insecure"),
         ("cannot load Zenoh config",)),
        (("model-info", "--scenario", "nope"), ("no such scenario 'nope'",)),
        (("export-model", "--scenario", "nope", "--out", str(tmp_path / "m")),
         ("no such scenario 'nope'",)),
        (("monitor", "--duration", "-1"), ("--duration",)),
        (("monitor", "--connect", "tcp/127.0.0.1:1", "--once"),
         ("cannot reach", "tcp/127.0.0.1:1", "within 5 s")),          # the monitor's default
        (("agent", "--id", "1", "--run-config", str(tmp_path / "none.json")), ("--run-config",)),
        (("export-model", "--out", "/proc/no/such/dir"), ("export-model", "/proc/no")),
        (("--plant-substeps", "x"), ("--plant-substeps",)),
    ]
    # independent processes, two at a time (each is mostly Python's start-up on one core)
    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = list(pool.map(lambda case: cli(*case[0]), cases))
    for (_, needles), proc in zip(cases, procs):
        one_line_error(proc, *needles)


def test_an_unreachable_connect_is_one_line_and_writes_nothing(tmp_path):
    """`run --connect` to an endpoint where nothing listens: the launcher opens its bus before
    any work, so the one line comes after --connect-timeout and no runs/<time>/ is left."""
    proc = subprocess.run([sys.executable, str(ROOT / "launch.py"), "run", "--connect",
                           "tcp/127.0.0.1:1", "--insecure", "--connect-timeout", "1"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    one_line_error(proc, "cannot reach", "tcp/127.0.0.1:1", "within 1 s")
    assert not list(tmp_path.iterdir()), list(tmp_path.rglob("*"))


# ------------------------------------------------------------------------- run directories

def test_run_directories_never_collide_and_old_runs_are_not_mixed_in(tmp_path):
    from launcher.results import claim_run_dir, default_run_dir

    dirs = {default_run_dir(tmp_path) for _ in range(5)}      # all within one second
    assert len(dirs) == 5 and all(d.is_dir() and not any(d.iterdir()) for d in dirs)
    out = tmp_path / "run"
    first = cli("run", "--steps", "2", *FAST, "--out", str(out))
    assert first.returncode == 0, first.stderr[-2000:]
    (out / "roles").mkdir()
    (out / "roles" / "agent-9.json").write_text("{}")          # an older run's file
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    again = cli("run", "--steps", "3", *FAST, "--out", str(out))
    one_line_error(again, f"--out {out}", "not empty", "--force")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before  # nothing lost
    forced = cli("run", "--steps", "3", *FAST, "--out", str(out), "--force")
    assert forced.returncode == 0, forced.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["steps"] == 3
    assert not (out / "roles").exists()
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.tex").write_text("mine")
    one_line_error(cli("run", "--steps", "2", *FAST, "--out", str(other), "--force"),
                   "not one")
    assert (other / "thesis.tex").read_text() == "mine"
    with pytest.raises(ValueError, match="not a directory"):
        claim_run_dir(other / "thesis.tex")


# -------------------------------------------------------------------- bring your own model

def test_an_exported_model_directory_runs_and_bad_files_are_named(tmp_path):
    from plant.model import build_model, save_model

    model_dir = save_model(build_model("paper"), tmp_path / "model")
    out = tmp_path / "run"
    proc = cli("run", "--model", str(model_dir), "--steps", "3", *FAST, "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["scenario"] == str(model_dir) and s["agents"] == 6
    assert s["rms_final_m"] < 0.8 * s["rms_initial_m"]
    ref = cli("run", "--steps", "3", *FAST, "--out", str(tmp_path / "ref"))
    assert ref.returncode == 0
    r = json.loads((tmp_path / "ref" / "summary.json").read_text())
    assert s["rms_final_m"] == pytest.approx(r["rms_final_m"], rel=1e-9)   # the same model
    broken = tmp_path / "broken"
    shutil.copytree(model_dir, broken)
    (broken / "K.mtx").unlink()
    one_line_error(cli("run", "--scenario", str(broken), "--steps", "2", *FAST,
                       "--out", str(tmp_path / "b1")), "K.mtx", "missing file")
    assert not (tmp_path / "b1").exists()                       # nothing left behind
    (broken / "model.json").write_text("{ not json")
    one_line_error(cli("run", "--scenario", str(broken), *FAST), "model.json", "not valid JSON")
    (broken / "model.json").unlink()
    one_line_error(cli("run", "--model", str(broken), *FAST), "model.json", "missing file")


# ------------------------------------------------------------------------------- Ctrl-C

def test_ctrl_c_in_process_writes_the_summary_of_the_steps_done(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "launch.py", "run", "--steps", "1000",
                             "--transport", "inproc", "--estimator", "truth", "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    with reaped(proc):
        for line in proc.stderr:                                # progress: step 100/1000
            if "step  100/1000" in line:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    s = json.loads((out / "summary.json").read_text())
    assert s["interrupted"] is True and 100 <= s["steps"] < 1000
    assert f"interrupted after step {s['steps']} of 1000" in err
    assert str(out / "summary.json") in err


# --------------------------------------------------------------- the monitor of a local run

class Screen:
    """A minimal terminal (enough for rich's Live): text, CR, LF, cursor up, erase line,
    SGR and mode sequences ignored; ``rows`` × ``cols`` cells."""

    CSI = re.compile(r"\x1b\[([?0-9;]*)([A-Za-z])")

    def __init__(self, rows=24, cols=80):
        self.rows, self.cols = rows, cols
        self.lines = [""] * rows
        self.y = self.x = 0
        self.max_width = 0

    def feed(self, text: str) -> None:
        i = 0
        while i < len(text):
            m = self.CSI.match(text, i)
            if m:
                arg, cmd = m.groups()
                n = int(arg) if arg.isdigit() else 1
                if cmd == "A":
                    self.y = max(0, self.y - n)
                elif cmd == "K":
                    self.lines[self.y] = self.lines[self.y][:self.x] if arg in ("", "0") else ""
                i = m.end()
                continue
            ch = text[i]
            if ch == "\r":
                self.x = 0
            elif ch == "\n":
                self.x = 0
                if self.y == self.rows - 1:
                    self.lines = self.lines[1:] + [""]
                else:
                    self.y += 1
            elif ch == "\x1b":
                i += 2 if i + 1 < len(text) and text[i + 1] in "()78=>" else 1
                continue
            elif ch >= " ":
                row = self.lines[self.y].ljust(self.x)
                self.lines[self.y] = row[:self.x] + ch + row[self.x + 1:]
                self.x += 1
                self.max_width = max(self.max_width, self.x)
            i += 1

    def text(self) -> str:
        return "\n".join(self.lines)


def test_monitor_without_a_run_says_what_to_do(tmp_path):
    env = dict(os.environ, REFLECTOR_RUNS_DIR=str(tmp_path / "runs"))
    proc = cli("monitor", "--once", env=env, timeout=60)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert "no run on this machine" in last and "python launch.py run" in last
    assert "--connect tcp/HOST:PORT" in last and "Traceback" not in proc.stderr


def test_monitor_finds_a_local_run_with_no_options_in_80x24(tmp_path):
    """The README's main job in one terminal, `launch.py monitor` with no option in another
    (an 80×24 pseudo-terminal): it finds the run, shows all six agents, the step total, the
    ETA and the events line on one screen; Ctrl-C of the run writes the summary of the steps
    done and the run's record disappears."""
    import pexpect

    registry = tmp_path / "registry"
    env = dict(os.environ, REFLECTOR_RUNS_DIR=str(registry), PYTHONPATH=str(ROOT))
    env.pop("COLUMNS", None)
    env.pop("LINES", None)
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "launch.py", "run", "--steps", "3000",
                            "--estimator", "truth", "--no-monitor", "--out", str(out),
                            "--namespace", unique_ns("test/cli")],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                       signal.SIG_DFL))
    mon = None
    try:
        mon = pexpect.spawn(sys.executable, ["launch.py", "monitor"], cwd=str(ROOT), env=env,
                            dimensions=(24, 80), encoding="utf-8", codec_errors="replace")
        screen = Screen(24, 80)
        deadline = time.monotonic() + 240
        want = [re.compile(rf"^\s+{i} live\s+yes", re.M) for i in range(1, 7)]
        while time.monotonic() < deadline:
            try:
                screen.feed(mon.read_nonblocking(100000, timeout=1.0))
            except pexpect.TIMEOUT:
                pass
            text = screen.text()
            m = re.search(r"step (\d+) of 3000", text)
            if m and int(m.group(1)) >= 20 and all(w.search(text) for w in want) \
                    and re.search(r"ETA \d", text):
                break
            assert run.poll() is None, run.communicate()[1][-3000:]
            assert mon.isalive(), text
        else:
            pytest.fail("the monitor never showed the run:\n" + screen.text())
        assert "events: " in text and "agents: 6 live (of 6)" in text
        assert "the run of pid" in text or "run in progress" in text
        assert screen.max_width <= 80
        assert "agents joined 6 of 6" not in text                 # startup is over
        run.send_signal(signal.SIGINT)                            # Ctrl-C of the main job
        _, err = run.communicate(timeout=90)
        assert run.returncode == 130, err[-3000:]
        s = json.loads((out / "summary.json").read_text())
        assert s["interrupted"] is True and 20 <= s["steps"] < 3000
        assert str(out / "summary.json") in err
        assert "agents joined 6 of 6" in err                      # piped startup progress
        assert not list(registry.glob("run-*.json"))              # the record is gone
    finally:
        stop(run, signal.SIGKILL, grace_s=30)
        if mon is not None and mon.isalive():
            mon.kill(signal.SIGTERM)
            mon.close(force=True)


def test_local_run_records(tmp_path, monkeypatch):
    from launcher import local_runs

    monkeypatch.setenv(local_runs.ENV, str(tmp_path / "reg"))
    assert local_runs.local_runs() == []
    mine = local_runs.RunRecord(namespace="dmpc", steps=200, agents=6, phase="starting")
    assert oct((tmp_path / "reg").stat().st_mode & 0o777) == "0o700"
    assert oct(mine.path.stat().st_mode & 0o777) == "0o600"
    mine.update(phase="starting the processes", endpoint="tcp/127.0.0.1:5")
    dead = tmp_path / "reg" / "run-999999999.json"               # a launcher that was killed
    dead.write_text(json.dumps({"pid": 999999999, "namespace": "dmpc", "started": 1e12}))
    (tmp_path / "reg" / "run-junk.json").write_text("{ not json")
    runs = local_runs.local_runs()
    assert [r["pid"] for r in runs] == [os.getpid()]
    assert runs[0]["endpoint"] == "tcp/127.0.0.1:5" and runs[0]["steps"] == 200
    assert not dead.exists()                                      # the stale record went
    assert local_runs.local_runs("other/ns") == []
    mine.remove()
    assert local_runs.local_runs() == []


def test_run_live_view_in_80x24_shows_the_startup_then_every_agent(tmp_path):
    """`launch.py run` on a terminal: the start-up phases first (the model, the offline
    matrices, agents joining k of S), then every agent, the step total and the events line,
    each frame within 80 columns."""
    import pexpect

    env = dict(os.environ, REFLECTOR_RUNS_DIR=str(tmp_path / "registry"))
    env.pop("COLUMNS", None)
    env.pop("LINES", None)
    proc = pexpect.spawn(sys.executable, ["launch.py", "run", "--steps", "60", "--estimator",
                                          "truth", "--out", str(tmp_path / "run"),
                                          "--namespace", unique_ns("test/live")],
                         cwd=str(ROOT), env=env, dimensions=(24, 80), encoding="utf-8",
                         codec_errors="replace")
    screen = Screen(24, 80)
    seen_startup, seen_agents = set(), False
    try:
        deadline = time.monotonic() + 300
        while proc.isalive() and time.monotonic() < deadline:
            try:
                screen.feed(proc.read_nonblocking(100000, timeout=0.5))
            except pexpect.TIMEOUT:
                pass
            except pexpect.EOF:
                break
            text = screen.text()
            for phase in ("offline matrices for 6 agents", "agents joined"):
                if "starting: " + phase in text or ("starting: " in text and phase in text):
                    seen_startup.add(phase)
            if re.search(r"step \d+ of 60", text) and "events: " in text and \
                    all(re.search(rf"^\s+{i} live\s+yes", text, re.M) for i in range(1, 7)):
                seen_agents = True
        proc.expect(pexpect.EOF, timeout=120)
    finally:
        if proc.isalive():
            proc.kill(signal.SIGINT)
            proc.close(force=True)
    proc.close()
    assert proc.exitstatus == 0, screen.text()
    assert seen_startup == {"offline matrices for 6 agents", "agents joined"}, seen_startup
    assert seen_agents, screen.text()
    assert screen.max_width <= 80
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["steps"] == 60


def test_input_blocks_even_or_uneven():
    """The default is 8 uneven blocks over the default 16-period horizon; --blocks N gives N
    even ones; the two together, or periods that are not whole numbers, are one-line errors;
    periods that do not fill the horizon are named by the MPC."""
    from controllers.mpc import default_block_periods
    from launcher.system import mpc_settings, load_run_model

    assert RunConfig().resolved_block_periods == (1, 1, 1, 1, 2, 2, 4, 4) == default_block_periods(16)
    assert default_block_periods(8) == (1, 1, 1, 1, 2, 2)
    assert default_block_periods(10) == (1, 1, 1, 1, 2, 2, 2)
    assert default_block_periods(3) == (1, 1, 1)
    assert RunConfig(blocks=16).resolved_block_periods == () and RunConfig(blocks=16).resolved_blocks == 16
    assert RunConfig(horizon=0.16).resolved_block_periods == (1, 1, 1, 1, 2, 2)
    assert RunConfig(moves="free").resolved_block_periods == ()
    cfg = RunConfig(block_periods="2,2,4,8")
    s = mpc_settings(cfg, load_run_model(cfg))
    assert s.n_moves == 4 and s.block_periods == (2, 2, 4, 8)
    assert s.schedule().sum(axis=0).tolist() == [5.0, 4.0, 8.0, 16.0]   # points per block
    with pytest.raises(ConfigError, match="give one of them"):
        RunConfig(blocks=4, block_periods="4,4,4,4")
    one_line_error(cli("run", "--block-periods", "1,x", *FAST), "--block-periods", "whole numbers")
    one_line_error(cli("run", "--blocks", "2", "--block-periods", "8,8", *FAST), "--blocks",
                   "--block-periods")
    proc = cli("run", "--steps", "2", "--block-periods", "1,1,2", *FAST)
    assert proc.returncode != 0 and "summing to the 16 sampling periods" in proc.stderr


def test_every_startup_phase_of_a_zenoh_run_is_a_progress_line(tmp_path):
    """`launch.py run` over Zenoh, piped: the header, then one line for every start-up phase
    the summary records (from "opening the bus" to "agents joined 6 of 6"), in order, each
    with its seconds since the run began, before the first step's line."""
    out = tmp_path / "r"
    proc = cli("run", "--steps", "2", "--estimator", "truth", "--no-monitor", "--out", str(out),
               "--namespace", unique_ns("test/phases"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stderr.splitlines()
    assert " run: DMPC, 6 agents, 2 steps (zenoh); run directory " in lines[0], lines[0]
    phases = json.loads((out / "summary.json").read_text())["startup"]["phases_s"]
    assert list(phases)[0] == "opening the bus" and "agents joined 6 of 6" in phases
    timed = [m for m in (re.match(r"^  (.+?)  \(\s*(\d+\.\d) s\)$", line)
                         for line in lines[1:]) if m]
    first_step = next(i for i, m in enumerate(timed) if m.group(1).startswith("step "))
    startup = timed[:first_step]
    said = [m.group(1).split(" (")[0] for m in startup]
    assert [p for p in phases if p not in said] == [], (phases, said)
    seconds = [float(m.group(2)) for m in startup]
    assert seconds == sorted(seconds)
