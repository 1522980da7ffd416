"""`ffjax study` end to end in subprocesses: an interrupted study resumes to the same
files, a run split over two (forced) CPU devices equals the single-device run, two
processes of one study merge to the single process's file, and an unreachable pair is
reported while the others are solved.  Three easy planar2 pairs,
the fast path only (``--no-robust``), 100 RK4 steps: the subprocesses share the
worker's persistent compile cache (conftest), so only the first run of each device count compiles."""

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

# Module fixtures compile once: keep this file on one pytest-xdist worker.
pytestmark = pytest.mark.xdist_group("study")

ROOT = os.path.join(os.path.dirname(__file__), "..")
PAIRS = [(0.5, 0.3, 0.8, 0.6), (3.0, 0.3, 0.8, 0.6), (0.9, 0.25, 0.75, 0.45), (0.45, 0.7, 0.6, 0.55)]


def _env(devices: int = 1, cache_writes: bool = True) -> dict:
    env = dict(os.environ)
    if not cache_writes:  # a process killed mid-write would leave a partial cache entry
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1e9"
    env["JAX_PLATFORMS"] = "cpu"
    # Always explicit: without it the command line makes one CPU device per core.
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _cmd(pairs, out, *extra):
    return [sys.executable, "-m", "ffjax.cli", "study", "--system", "planar2", "--pairs", str(pairs), "--time", "4",
            "--out", str(out), "--chunk", "2", "--steps", "100", "--no-robust", "--quiet", *extra]


def _rows(out):
    with open(os.path.join(out, "results.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def pairs_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("pairs") / "pairs.csv"
    path.write_text("start_x,start_y,goal_x,goal_y\n" + "".join(",".join(map(str, p)) + "\n" for p in PAIRS))
    return path


@pytest.fixture(scope="module")
def uninterrupted(pairs_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "study"
    run = subprocess.run(_cmd(pairs_file, out), env=_env(), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr
    return out


def test_unreachable_pair_reported_and_the_rest_solved(uninterrupted):
    rows = _rows(uninterrupted)
    assert [r["index"] for r in rows] == ["0", "1", "2", "3"]
    assert rows[1]["reference"] == "unreachable" and rows[1]["converged"] == "false" and rows[1]["cost_optimal"] == ""
    for r in (rows[0], rows[2], rows[3]):
        assert r["converged"] == "true", r
        assert float(r["residual"]) <= 1e-9
        assert 0.0 < float(r["reduction"]) < 1.0
    # --no-robust: single shooting alone, recorded (a resume with the fallback stage is refused).
    with open(os.path.join(uninterrupted, "study.json")) as fh:
        assert json.load(fh)["collocation"] == "spatial"


def test_killed_study_resumes_to_identical_files(pairs_file, uninterrupted, tmp_path):
    out = tmp_path / "study"
    proc = subprocess.Popen(_cmd(pairs_file, out), env=_env(cache_writes=False), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    res = out / "results.csv"
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None:
        if res.exists() and len(res.read_text().splitlines()) >= 3:  # header + the first chunk of 2
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(res.read_text().splitlines()) - 1
    assert 2 <= n_before < len(PAIRS), "the study finished before it could be interrupted"
    again = subprocess.run(_cmd(pairs_file, out), env=_env(), capture_output=True, text=True, timeout=900)
    assert again.returncode == 2 and "--resume" in again.stderr  # never a silent overwrite
    resumed = subprocess.run(_cmd(pairs_file, out, "--resume"), env=_env(), capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    assert res.read_text() == (uninterrupted / "results.csv").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == len(PAIRS) and summary["n_solved_this_run"] == len(PAIRS) - n_before  # the rate's pairs


def test_two_cpu_devices_give_the_single_device_results(pairs_file, uninterrupted, tmp_path):
    out = tmp_path / "study"
    run = subprocess.run(_cmd(pairs_file, out), env=_env(devices=2), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr
    assert len(json.loads((out / "summary.json").read_text())["devices"]) == 2
    a, b = _rows(out), _rows(uninterrupted)
    for ra, rb in zip(a, b):
        assert ra["converged"] == rb["converged"] and ra["iterations"] == rb["iterations"]
        for key in ("cost_straight", "cost_optimal", "reduction"):
            if rb[key]:
                assert float(ra[key]) == pytest.approx(float(rb[key]), rel=1e-10)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_processes_give_the_single_process_files(pairs_file, uninterrupted, tmp_path):
    """Two processes of one study (``--distributed``, jax.distributed's coordinator on this
    machine) solve alternate chunks into their own part files; the one that finds both
    parts complete writes ``results.csv``: the single process's file, byte for byte.  A
    resumed part with another process count is refused."""
    out = tmp_path / "study"
    port = _free_port()
    logs = [(tmp_path / f"stdout{i}", tmp_path / f"stderr{i}") for i in range(2)]  # files: no pipe fills up
    procs = []
    for i, (o, e) in enumerate(logs):
        with open(o, "w") as fo, open(e, "w") as fe:
            procs.append(subprocess.Popen(_cmd(pairs_file, out, "--distributed", "--coordinator", f"127.0.0.1:{port}",
                                               "--num-processes", "2", "--process-id", str(i)),
                                          env=_env(cache_writes=False), stdout=fo, stderr=fe))
    codes = [p.wait(timeout=900) for p in procs]
    assert codes == [0, 0], [e.read_text()[-2000:] for _, e in logs]
    summaries = [json.loads(o.read_text()) for o, _ in logs]
    assert any(x["merged"] for x in summaries)
    for x in summaries:  # the merging process's summary is the study's, the other its part's
        assert x["n"] == (len(PAIRS) if x["merged"] else 2)
    part1 = out / "results.part-1-of-2.csv"
    with open(out / "results.part-0-of-2.csv", newline="") as fh0, open(part1, newline="") as fh1:
        assert [r["index"] for r in csv.DictReader(fh0)] == ["0", "1"]  # chunk 0 (of 2 pairs)
        assert [r["index"] for r in csv.DictReader(fh1)] == ["2", "3"]  # chunk 1
    expected = (uninterrupted / "results.csv").read_text()
    assert (out / "results.csv").read_text() == expected
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == len(PAIRS) and summary["processes"] == 2
    refused = subprocess.run(_cmd(pairs_file, out, "--resume"), env=_env(), capture_output=True, text=True, timeout=900)
    assert refused.returncode == 2 and "processes" in refused.stderr
    # Process 1 killed inside its append (its last row cut), resumed on its own, without a
    # coordinator: it drops the cut row, solves that pair again and merges the same file.
    data = part1.read_bytes()
    part1.write_bytes(data[: data.rindex(b"\n", 0, len(data) - 1) + 12])
    (out / "results.csv").unlink()
    resumed = subprocess.run(_cmd(pairs_file, out, "--resume", "--num-processes", "2", "--process-id", "1"),
                             env=_env(cache_writes=False), capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads(resumed.stdout)["merged"] and json.loads(resumed.stdout)["n_solved_this_run"] == 1
    assert part1.read_bytes() == data and (out / "results.csv").read_text() == expected


@pytest.mark.parametrize("flags,message", [(["--coordinator", "127.0.0.1:1"], "--coordinator goes with --distributed"),
                                           (["--process-id", "1"], "--num-processes and --process-id together")])
def test_process_flags_are_checked_before_any_work(pairs_file, tmp_path, flags, message):
    run = subprocess.run(_cmd(pairs_file, tmp_path / "study", *flags), env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert run.returncode != 0 and message in run.stderr and not (tmp_path / "study").exists()


def test_moved_study_resumes_and_other_pairs_are_refused(pairs_file, uninterrupted, tmp_path):
    out, moved_pairs = tmp_path / "moved", tmp_path / "pairs.csv"
    shutil.copytree(uninterrupted, out)
    shutil.copy(pairs_file, moved_pairs)
    resumed = subprocess.run(_cmd(moved_pairs, out, "--resume"), env=_env(), capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    assert (out / "results.csv").read_text() == (uninterrupted / "results.csv").read_text()
    assert json.loads((out / "summary.json").read_text())["n_solved_this_run"] == 0
    # A folder written before study.json had pairs_sha256 resumes on its older digest.
    meta = json.loads((out / "study.json").read_text())
    del meta["pairs_sha256"]
    (out / "study.json").write_text(json.dumps(meta))
    legacy = subprocess.run(_cmd(moved_pairs, out, "--resume"), env=_env(), capture_output=True, text=True, timeout=900)
    assert legacy.returncode == 0, legacy.stderr
    other = moved_pairs.read_text().replace("0.45", "0.46")
    assert other != moved_pairs.read_text()
    moved_pairs.write_text(other)
    refused = subprocess.run(_cmd(moved_pairs, out, "--resume"), env=_env(), capture_output=True, text=True, timeout=900)
    assert refused.returncode == 2 and "different study" in refused.stderr and "pairs_digest" in refused.stderr
    assert (out / "results.csv").read_text() == (uninterrupted / "results.csv").read_text()
    # Edits that leave the weighted-sum digest as it is are caught by the sha256.
    fresh = tmp_path / "fresh"
    shutil.copytree(uninterrupted, fresh)
    a, b, *rest = PAIRS[0]
    moved_pairs.write_text(pairs_file.read_text().replace(",".join(map(str, PAIRS[0])),
                                                          ",".join(map(str, (a + 0.02, b - 0.01, *rest)))))
    refused = subprocess.run(_cmd(moved_pairs, fresh, "--resume"), env=_env(), capture_output=True, text=True, timeout=900)
    assert refused.returncode == 2 and "pairs_sha256" in refused.stderr and "pairs_digest" not in refused.stderr


def test_atomic_file_replaces_whole_or_leaves_the_old_file(tmp_path):
    from ffjax.atomic import atomic_file

    path = tmp_path / "summary.json"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(str(path)) as fh:
            fh.write("half")
            raise RuntimeError("killed mid-write")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["summary.json"]  # no stray sibling
    with atomic_file(str(path)) as fh:
        fh.write("new")
    mask = os.umask(0)
    os.umask(mask)
    assert path.read_text() == "new" and (path.stat().st_mode & 0o777) == 0o666 & ~mask


def test_a_chunk_cut_by_a_kill_is_solved_again_whole(tmp_path, monkeypatch):
    """The robust mode's neighbour rounds make a pair's result depend on its chunk, so a
    resume after a kill inside an append solves that chunk again with all its pairs (the
    finished ones too) and appends only the missing rows: the same file as a run without
    the kill.  (The solve is replaced by one whose records depend on the whole chunk.)
    Another chunk size is refused with the neighbour rounds on, not without them."""
    from ffjax import study

    blocks, rounds = [], []

    def solve_chunk(system, pairs, duration, config, chunk):
        blocks.append(len(pairs))
        rounds.append(config.neighbour_rounds)
        together = float(pairs.sum())  # every record knows its companions
        return [dict(reference="ok", converged=True, cost_straight=1.0, cost_optimal=together + i, reduction=0.5,
                     residual=1e-12, iterations=3, peak_torque=0.1, path="neighbour") for i in range(len(pairs))]

    monkeypatch.setattr(study, "solve_chunk", solve_chunk)
    monkeypatch.setattr("ffjax.plot.study_figures", lambda *a, **k: [])
    run = dict(system_name="planar2", n=5, seed=3, pairs_file=None, duration=4.0, chunk=2, quiet=True)
    study.run_study(out=str(tmp_path / "full"), **run)
    expected = (tmp_path / "full" / "results.csv").read_text()
    assert blocks == [2, 2, 1] and rounds == [2, 2, 2]
    cut = tmp_path / "cut"
    shutil.copytree(tmp_path / "full", cut)
    lines = expected.splitlines(keepends=True)
    # The header, chunk 0, the first row of chunk 1 and its second cut short.
    (cut / "results.csv").write_text("".join(lines[:4]) + lines[4][:10])
    blocks.clear()
    summary = study.run_study(out=str(cut), resume=True, **run)
    assert blocks == [2, 1] and summary["n_solved_this_run"] == 2
    assert (cut / "results.csv").read_text() == expected
    with pytest.raises(ValueError, match="chunk"):
        study.run_study(out=str(cut), resume=True, **dict(run, chunk=3))
    plain = tmp_path / "plain"
    study.run_study(out=str(plain), neighbours=False, **run)
    study.run_study(out=str(plain), resume=True, neighbours=False, **dict(run, chunk=3))  # chunks do not matter there
    assert rounds[-1] == 0
    # A folder from before the neighbour rounds resumes only without them.
    meta = json.loads((plain / "study.json").read_text())
    del meta["neighbour_rounds"]
    (plain / "study.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="--no-neighbours"):
        study.run_study(out=str(plain), resume=True, **run)
    # study.json records the root finders' integration; a folder from before it was solved
    # with RK4 at its steps: it resumes so, and is refused with rk8.
    meta = json.loads((tmp_path / "full" / "study.json").read_text())
    assert (meta["shooting_method"], meta["shooting_steps"]) == ("rk4", 200)
    for key in ("shooting_method", "shooting_steps"):
        del meta[key]
    (cut / "study.json").write_text(json.dumps(meta))
    assert study.run_study(out=str(cut), resume=True, **run)["n_solved_this_run"] == 0
    with pytest.raises(ValueError, match="shooting_method"):
        study.run_study(out=str(cut), resume=True, shooting_method="rk8", **run)
    with pytest.raises(ValueError, match="shooting_steps"):
        study.run_study(out=str(tmp_path / "full"), resume=True, shooting_steps=100, **run)
