"""Faults inside the run's own processes and disks (docs/runtime.md, "Failures"): a role whose
loop raises ends at once with its files written, a full disk is named and loses nothing that was
written, one run per run directory, certificates and keys checked as TLS and ssh would, no
scenario number that breaks the model, cached matrices checked as the math says, and a summary
that lists every failure."""
from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from harness import reaped

ROOT = Path(__file__).resolve().parent.parent


def _cli(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, env=env)


def _one_line_error(proc, *needles, code=2):
    assert proc.returncode == code, (proc.returncode, proc.stderr[-3000:])
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr[-3000:]
    for n in needles:
        assert n in lines[0], lines[0]


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str):
    """A tmpfs of ``size`` mounted at ``where`` for the block (unmounted after it whatever
    happens); the test is skipped, saying why, where mounting is not permitted."""
    where.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs",
                        str(where)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip() or p.returncode}): the "
                    "full-disk tests need root or CAP_SYS_ADMIN")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _fill(d: Path) -> None:
    """Fill the file system of ``d`` to the last block."""
    try:
        with open(d / "filler", "wb", buffering=0) as f:
            while True:
                f.write(b"\0" * 4096)
    except OSError:
        pass


def _trajectory(steps: int, n_in=30, n_obs=168):
    rng = np.random.default_rng(0)
    return {"t": np.arange(steps + 1) * 0.01, "rms_m": rng.random(steps + 1),
            "max_abs_m": rng.random(steps + 1), "u": rng.random((steps + 1, n_in)),
            "y": rng.random((steps + 1, n_obs))}


# --------------------------------------------------------------------------- a full disk

def test_a_full_disk_leaves_complete_files_and_names_the_ones_not_written(tmp_path):
    from launcher.results import ResultsWriteError, write_run

    with small_tmpfs(tmp_path / "disk", "256k") as disk:
        summary = {"steps": 3000, "rms_final_m": 2.7e-5}
        records = [{"kind": "step", "k": k, "iterations": 3} for k in range(3000)]
        with pytest.raises(ResultsWriteError) as e:       # the trajectory alone is ~5 MB
            write_run(disk / "run", summary, records, _trajectory(3000))
        msg = str(e.value)
        assert "no space left" in msg and "ENOSPC" in msg and "\n" not in msg
        assert "trajectory.npz" in msg.split(";")[0] or "telemetry.jsonl" in msg.split(";")[0]
        assert "not written" in msg and str(disk / "run" / "trajectory.npz") in msg
        # small before large: the summary is there and complete; no empty or temporary file
        assert json.loads((disk / "run" / "summary.json").read_text()) == summary
        files = list((disk / "run").iterdir())
        assert all(f.stat().st_size > 0 for f in files), files
        assert not [f for f in files if f.name.endswith(".tmp")], files
        # a file that was complete stays complete when its rewrite finds the disk full
        _fill(disk)
        with pytest.raises(ResultsWriteError, match="summary.json"):
            write_run(disk / "run", {"steps": 1, "padding": "x" * 100000}, [], _trajectory(1))
        assert json.loads((disk / "run" / "summary.json").read_text()) == summary


def test_a_read_only_file_system_is_named(tmp_path):
    from launcher.results import ResultsWriteError, write_run

    with small_tmpfs(tmp_path / "ro", "64k") as disk:
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        with pytest.raises(ResultsWriteError, match=r"summary.json: read-only file system \(EROFS\)"):
            write_run(disk, {"steps": 1}, [], _trajectory(1))


def test_a_full_disk_leaves_no_half_cache_entry(tmp_path):
    from launcher.config import RunConfig
    from launcher.results import ResultsWriteError
    from launcher.system import build_system, load_run_model

    model = load_run_model(RunConfig(steps=5))
    with small_tmpfs(tmp_path / "disk", "1m") as disk:
        with pytest.raises(ResultsWriteError, match="no space left"):
            build_system(RunConfig(steps=5), model, cache_dir=disk / "offline").warm_cache()
        assert not [p for p in (disk / "offline").iterdir() if ".tmp" in p.name]


def test_a_run_on_a_full_disk_says_which_files_and_ends(tmp_path):
    """The disk fills during the run: the roles say which file they could not write and exit
    at once, the launcher names them and what it could not write itself (exit 2); nothing
    written is empty."""
    with small_tmpfs(tmp_path / "disk", "40m") as disk:
        out = disk / "run"
        proc = subprocess.Popen([sys.executable, "launch.py", "run", "--out", str(out),
                                 "--no-monitor", "--no-multicast", "--quiet", "--namespace",
                                 f"full{os.getpid()}", "--steps", "30"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        with reaped(proc):
            t_end = time.monotonic() + 300            # every role up, the loop under way
            while time.monotonic() < t_end and proc.poll() is None and not all(
                    f"agent {i} ready" in _read(out / "logs" / f"agent-{i}.log")
                    for i in range(1, 7)):
                time.sleep(0.2)
            _fill(disk)
            stdout, stderr = proc.communicate(timeout=300)     # (the launcher's own budget
        assert proc.returncode == 2, stderr[-3000:]            # would be 480 s)
        assert "the plant could not write its results" in stderr, stderr[-3000:]
        assert str(out / "roles" / "plant.npz") in stderr
        assert f"cannot write {out / 'summary.json'}: no space left" in stderr
        assert "Traceback" not in stderr
        assert all(f.stat().st_size > 0 for f in out.rglob("*") if f.is_file()
                   and f.suffix in (".json", ".npz", ".jsonl"))
        assert not [f for f in out.rglob("*.tmp")]
        assert not (out / "summary.json").exists() or json.loads((out / "summary.json").read_text())


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


# ------------------------------------------------------------------------ a crashed role

SITECUSTOMIZE = '''
import os, sys
def _crash_at(cls, step, what):
    orig = cls._on_measurement
    def _on_measurement(self, meas, *a, **k):
        if meas.k == step:
            raise RuntimeError(what)
        return orig(self, meas, *a, **k)
    cls._on_measurement = _on_measurement
argv = sys.argv[1:]
if argv[:1] == ["coordinator"]:
    from coordinator.node import CoordinatorNode
    _crash_at(CoordinatorNode, int(os.environ["CRASH_COORDINATOR_AT"]), "injected coordinator fault")
elif argv[:1] == ["agent"] and argv[argv.index("--id") + 1] == os.environ.get("CRASH_AGENT"):
    from controllers.node import AgentNode
    _crash_at(AgentNode, int(os.environ["CRASH_AGENT_AT"]), "injected agent fault")
'''


class _OneItem:
    """A transport that delivers one item, then nothing."""

    def __init__(self):
        self.items = ["an item"]

    def receive(self, timeout):
        return self.items.pop() if self.items else None


class _Raises:
    def handle(self, item):
        raise RuntimeError("the node cannot take it")

    def tick(self, now):
        pass


def test_the_loop_of_a_role_that_raises_returns_crashed_with_the_error():
    import argparse

    from launcher import roles

    args = argparse.Namespace(parent_pid=None, idle_timeout=30.0, role="coordinator")
    stop = argparse.Namespace(requested=False)
    why = roles._serve(_OneItem(), _Raises(), stop, args, lambda: False)
    assert why == roles.CRASHED
    assert roles.LOOP_STATS["error"] == "RuntimeError: the node cannot take it"


@pytest.mark.parametrize("error, code, words", [
    ("RuntimeError('a bug')", 1, "RuntimeError: a bug"),
    ("ResultsWriteError('/x/plant.npz', 28, 'no space left on the device')", 4,
     "launch.py plant: error: cannot write /x/plant.npz: no space left on the device (ENOSPC)")])
def test_a_role_ends_at_once_whatever_its_main_raises(error, code, words):
    """`_role_entry`: the process ends (os._exit, so no thread of Zenoh's can keep it) with
    exit code 1 for an unhandled error, 4 for a file it could not write (one line)."""
    prog = ("import argparse, threading, time\n"
            "from launcher.roles import _role_entry\n"
            "from launcher.results import ResultsWriteError\n"
            "threading.Thread(target=time.sleep, args=(600,)).start()   # a non-daemon thread\n"
            f"def main(args):\n    raise {error}\n"
            "_role_entry(main)(argparse.Namespace(role='plant'))\n")
    p = subprocess.run([sys.executable, "-c", prog], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == code, p.stderr
    assert words in p.stderr, p.stderr


@pytest.mark.slow
def test_a_crashed_role_exits_with_its_files_and_the_others_go_on(tmp_path):
    """Agent 2's loop raises at step 3, the coordinator's at step 6 (an error injected through
    sitecustomize in those processes only): each writes its files and exits at once, so the
    coordinator drops agent 2 and the plant applies its coordinator-loss policy; the summary
    lists agent 2 as an unplanned failure, both crashes with their errors, the coordinator's own
    rejection counts, and the run fails (exit 1) saying so."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(hook), str(ROOT)]),
               CRASH_COORDINATOR_AT="6", CRASH_AGENT="2", CRASH_AGENT_AT="3")
    out = tmp_path / "crash"
    p = _cli("run", "--out", str(out), "--no-monitor", "--no-multicast", "--quiet",
             "--namespace", f"crash{os.getpid()}", "--steps", "12", env=env, timeout=400)
    assert p.returncode == 1, p.stderr[-3000:]
    assert "the coordinator was lost at step" in p.stderr and "no drill asked" in p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 12
    coord = json.loads((out / "roles" / "coordinator.json").read_text())
    assert coord["why"] == "crashed" and "injected coordinator fault" in coord["error"]
    agent = json.loads((out / "roles" / "agent-2.json").read_text())
    assert agent["why"] == "crashed" and "injected agent fault" in agent["error"]
    lost = s["coordinator_lost"]
    assert lost["planned"] is False and lost["exit_code"] == 1 and lost["why"] == "crashed"
    assert 6 <= lost["plant_detected_at_step"] <= 8, lost        # at once, not after 120 s
    crashed = {c["role"]: c for c in s["crashed_roles"]}
    assert set(crashed) == {"coordinator", "agent-2"} and crashed["agent-2"]["exit_code"] == 1
    failed = [f for f in s["failed_agents"] if f["id"] == 2]
    assert failed and failed[0]["planned"] is False and 2 <= failed[0]["died_at_step"] <= 5
    assert "coordinator" in s["rejected_messages_by_role"]
    assert "2 (step" in p.stdout and "unplanned" in p.stdout
    assert "injected coordinator fault" in (out / "logs" / "coordinator.log").read_text()


# ---------------------------------------------------------------- one owner per directory

def test_two_runs_on_the_same_out_at_the_same_moment_one_is_refused(tmp_path):
    out = tmp_path / "shared"
    argv = [sys.executable, "launch.py", "run", "--transport", "inproc", "--estimator",
            "truth", "--quiet", "--steps", "3", "--out", str(out)]
    procs = [subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    with reaped(procs):
        results = [(p.wait(timeout=300), p.communicate()[1]) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    refused = next(err for rc, err in results if rc == 2)
    assert len(refused.strip().splitlines()) == 1 and f"--out {out}" in refused, refused
    assert json.loads((out / "summary.json").read_text())["steps"] == 3


def test_a_held_run_directory_is_refused_even_with_force(tmp_path):
    from launcher.results import claim_run_dir, release_run_dir

    out = tmp_path / "mine"
    claim_run_dir(out)
    (out / "summary.json").write_text("{}")       # a run directory, in use
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r})\n"
            "from launcher.results import claim_run_dir\n"
            "try:\n"
            f"    claim_run_dir({str(out)!r}, replace=True)\n"
            "except ValueError as e:\n"
            "    print(e); sys.exit(2)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "in use by another run" in p.stdout, p.stdout + p.stderr
    assert (out / "summary.json").exists()
    release_run_dir(out)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    assert not (out / "summary.json").exists()


# ------------------------------------------------------------- certificates and keys

def _resign_ca(ks_dir: Path, not_before, not_after) -> None:
    """Replace the keystore's CA certificate by one with the same key and name but another
    validity (its role certificates stay valid and verify), and record its fingerprint."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization

    from bus_schemas.keystore import fingerprint

    old = x509.load_pem_x509_certificate((ks_dir / "ca.pem").read_bytes())
    key = serialization.load_pem_private_key((ks_dir / "ca.key").read_bytes(), password=None)
    b = (x509.CertificateBuilder().subject_name(old.subject).issuer_name(old.issuer)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(not_before).not_valid_after(not_after))
    for ext in old.extensions:
        b = b.add_extension(ext.value, critical=ext.critical)
    ca = b.sign(key, hashes.SHA256())
    (ks_dir / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    manifest = json.loads((ks_dir / "keystore.json").read_text())
    manifest["ca_sha256"] = fingerprint(ca)
    (ks_dir / "keystore.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("when", ["expired", "not-yet-valid"])
def test_a_ca_outside_its_validity_is_one_line(tmp_path, when):
    from bus_schemas.keystore import Keystore, KeystoreError, create_keystore

    create_keystore(tmp_path / "ks", 6)
    now = dt.datetime.now(dt.timezone.utc)
    if when == "expired":
        _resign_ca(tmp_path / "ks", now - dt.timedelta(days=30), now - dt.timedelta(days=1))
        words = "ca.pem expired on"
    else:
        _resign_ca(tmp_path / "ks", now + dt.timedelta(days=1), now + dt.timedelta(days=30))
        words = "ca.pem is not valid yet"
    with pytest.raises(KeystoreError, match=words):
        Keystore(tmp_path / "ks").files("plant")
    _one_line_error(_cli("run", "--steps", "2", "--no-monitor", "--no-multicast", "--quiet",
                         "--keys", str(tmp_path / "ks"), "--out", str(tmp_path / "run")),
                    words)


def test_a_private_key_others_can_read_is_refused_unless_forced(tmp_path):
    from bus_schemas.keystore import Keystore, KeystoreError, create_keystore
    from launcher.cli_args import bus_options_from_args

    ks = create_keystore(tmp_path / "ks", 6)
    os.chmod(ks.path / "plant.key", 0o644)
    with pytest.raises(KeystoreError, match=r"plant.key is readable by others \(mode 0644\)"):
        Keystore(ks.path).files("plant")
    assert Keystore(ks.path, open_keys_ok=True).files("plant")[1] == ks.path / "plant.key"
    os.chmod(ks.path / "plant.key", 0o640)                     # a group is others too
    with pytest.raises(KeystoreError, match="chmod 600"):
        Keystore(ks.path).files("plant")
    _one_line_error(_cli("run", "--steps", "2", "--no-monitor", "--no-multicast", "--quiet",
                         "--keys", str(ks.path), "--out", str(tmp_path / "run")),
                    "plant.key is readable by others", "--force")
    import launch

    args = launch.build_parser().parse_args(["plant", "--keys", str(ks.path), "--force"])
    assert bus_options_from_args(args).open_keys_ok
    from launcher.zenoh_run import _role_argv

    opts = bus_options_from_args(launch.build_parser().parse_args(
        ["run", "--keys", str(ks.path), "--force"]))
    assert "--force" in _role_argv("plant", tmp_path, "tls/127.0.0.1:1", opts,
                                   keystore=str(ks.path))


# ------------------------------------------------------------------------- scenario ranges

def _numbers(doc, prefix=""):
    """(path, value) of every number of a scenario document (lists of numbers by index)."""
    for k, v in doc.items():
        here = f"{prefix}{k}"
        if isinstance(v, dict):
            yield from _numbers(v, here + ".")
        elif isinstance(v, bool):
            continue
        elif isinstance(v, (int, float)):
            yield here, v


def _set(doc, path, value):
    import copy

    out = copy.deepcopy(doc)
    *parents, last = path.split(".")
    d = out
    for p in parents:
        d = d[p]
    d[last] = value
    return out


def _paper_doc():
    import tomllib

    with open(ROOT / "scenarios" / "paper.toml", "rb") as f:
        return tomllib.load(f)


@pytest.mark.parametrize("value", [1e300, -1e300, 1e-300])
def test_every_scenario_number_has_a_range(value):
    from plant.scenario import ScenarioError, parse_scenario

    doc = _paper_doc()
    keys = [p for p, _ in _numbers(doc) if not p.startswith("run.")]
    assert len(keys) >= 25
    accepted = []
    for path in keys:
        if value == 1e-300 and path in ("pzt.voltage_min_v", "pzt.voltage_max_v",
                                        "damping.zeta", "sensors.noise_sigma_m",
                                        "pzt.density_kg_m3", "support.hub_radius_m",
                                        "laminate.nu12"):
            continue        # these may be (nearly) zero: 0 V, no noise, a massless actuator …
        bad = _set(doc, path, value)
        try:
            parse_scenario(bad, "s.toml")
        except ScenarioError as e:
            assert str(e).startswith("s.toml: ") and "\n" not in str(e)
        else:
            accepted.append(path)
    assert not accepted, accepted


def test_a_huge_reflector_is_a_one_line_error_not_a_traceback(tmp_path):
    text = (ROOT / "scenarios" / "paper.toml").read_text().replace(
        "inscribed_diameter_m = 0.654", "inscribed_diameter_m = 1e300")
    (tmp_path / "huge.toml").write_text(text)
    _one_line_error(_cli("model-info", "--scenario", str(tmp_path / "huge.toml")),
                    "geometry.inscribed_diameter_m", "1e+300")


def test_a_run_of_a_billion_steps_is_refused():
    from launcher.config import ConfigError, RunConfig

    with pytest.raises(ConfigError, match="steps"):
        RunConfig(steps=10**9)


def test_a_scenario_that_passes_its_ranges_but_breaks_the_model_is_a_scenario_error(monkeypatch):
    import plant.model as model_mod
    from plant.dkt import ElementGeometryError
    from plant.scenario import ScenarioError

    def degenerate(sc):
        raise ElementGeometryError("element 7 has zero area")
    monkeypatch.setattr(model_mod, "assemble_model", degenerate)
    with pytest.raises(ScenarioError, match="cannot be built.*zero area"):
        model_mod.build_model("paper")


# -------------------------------------------------------------------- the offline cache

@pytest.mark.parametrize("damage", ["nan-in-G"] + [
    pytest.param(d, marks=pytest.mark.slow)      # the same recomputation path, ~10 s each
    for d in ("negated-G", "nan-in-gain", "unstable-filter", "indefinite-covariance")])
def test_a_cache_entry_rewritten_with_a_valid_hash_but_bad_values_is_recomputed(
        tmp_path, damage, caplog):
    import launcher.system as system_mod
    from launcher.config import RunConfig
    from launcher.system import build_system, load_run_model

    cfg = RunConfig(steps=5)
    model = load_run_model(cfg)
    build_system(cfg, model, cache_dir=tmp_path).warm_cache()
    want = build_system(cfg, model)
    kind = "mpc" if damage.endswith("G") else "kalman"
    for meta_file in tmp_path.glob(f"{kind}-*.json"):
        meta = json.loads(meta_file.read_text())
        d = meta_file.with_suffix("")
        if damage == "nan-in-G":
            G = np.load(d / "G.npy")
            G[0, 0] = np.nan
            np.save(d / "G.npy", G)
        elif damage == "negated-G":
            np.save(d / "G.npy", -np.load(d / "G.npy"))
        elif damage == "nan-in-gain":
            L = np.load(d / "gain.npy")
            L[3, 2] = np.nan
            np.save(d / "gain.npy", L)
        elif damage == "unstable-filter":
            meta["scalars"]["spectral_radius"] = 1.5
        else:
            P = np.load(d / "prior_cov.npy")
            np.save(d / "prior_cov.npy", P - 2 * np.abs(P).max() * np.eye(P.shape[0]))
        arrays = {f.stem: np.load(f) for f in d.glob("*.npy")}
        meta["arrays_sha256"] = system_mod._arrays_digest(arrays)   # an attacker's rehash
        meta_file.write_text(json.dumps(meta))
    with caplog.at_level(logging.WARNING, logger="launcher.system"):
        got = build_system(cfg, model, cache_dir=tmp_path)
        mpc, obs = got.make_mpc(1), got.make_observer(1)
    assert any("recomputing" in r.getMessage() for r in caplog.records), damage
    np.testing.assert_array_equal(mpc.G, want.make_mpc(1).G)
    want.make_observer(1)
    assert obs is not None
    np.testing.assert_array_equal(_kalman(got).gain, _kalman(want).gain)
    np.testing.assert_array_equal(_kalman(got).prior_cov, _kalman(want).prior_cov)
    assert _kalman(got).spectral_radius == _kalman(want).spectral_radius


def _kalman(system):
    return next(v for k, v in system._shared.items() if k[0] == "kalman")


# --------------------------------------------------------------------- what the summary says

def test_the_summary_lists_unplanned_deaths_and_a_coordinator_back():
    from launcher.summary import failed_agents_report, failed_agents_text
    from launcher.zenoh_run import _coordinator_episodes

    events = [{"event": "agent-dead", "agent": 3, "k": 50, "wall_s": 100.02},     # the drill
              {"event": "agent-dead", "agent": 5, "k": 330, "wall_s": 200.0},     # unplanned
              {"event": "agent-alive", "agent": 3, "k": 80, "wall_s": 150.0},
              {"event": "agent-dead", "agent": 1, "k": -1, "wall_s": 50.0},       # before 0
              {"event": "agent-dead", "agent": 4, "k": 40, "wall_s": 160.0}]      # hung, expired
    kills = [{"id": 3, "step": 50, "wall_s": 100.0}]
    failed = failed_agents_report(kills, events, np.ones(400), hangs=[{"id": 4, "step": 30}])
    by_id = {f["id"]: f for f in failed}
    assert by_id[3]["planned"] is True and by_id[3]["killed_before_step"] == 50
    assert by_id[3]["detected_at_step"] == 50
    assert by_id[5] == {"id": 5, "planned": False, "died_at_step": 330, "detected_at_step": 330}
    assert by_id[1]["planned"] is False and by_id[1]["died_at_step"] == -1
    assert by_id[4]["planned"] == "hang"
    text = failed_agents_text(failed)
    assert "5 (step 330, unplanned)" in text and "3 (step 50, drill)" in text
    ep = _coordinator_episodes([{"event": "coordinator-lost", "k": 40, "policy": "hold"},
                                {"event": "coordinator-back", "k": 47},
                                {"event": "coordinator-lost", "k": 90, "policy": "hold"}])
    assert ep == {"back_at_step": 47, "episodes": [{"lost_at_step": 40, "back_at_step": 47},
                                                   {"lost_at_step": 90, "back_at_step": None}]}
