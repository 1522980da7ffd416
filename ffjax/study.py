"""Monte Carlo endpoint studies: random or given pairs, chunked, resumable, split over devices and processes.

* Pairs come from ``--n/--seed`` (uniform in the system's box, spec §4) or a CSV file.
* Pairs are solved in vmapped chunks of a fixed size (the last one padded), so every chunk
  reuses one compiled program.  A chunk is one call of the solver: a pair that single
  shooting and the continuation miss may start from a solved pair of its chunk (the robust
  mode's neighbour rounds), so the chunk size is part of the study (``--no-neighbours``:
  not).  A chunk is split over the local devices (several GPUs, or
  CPU devices: the command line makes one per core), each device solving its own pairs
  (:mod:`ffjax.devices`), padded to a multiple of them.
* Each finished chunk is appended to ``results.csv`` (a part's file with several
  processes; flushed and fsynced) before the next starts; ``--resume`` continues after the
  last complete row (a row cut by a kill is dropped).  ``study.json`` records the
  configuration; a results folder that does not match it is refused, never overwritten.
* Several processes (hosts; ``ffjax study --distributed``) share a study: process ``p`` of
  ``P`` solves the chunks ``c`` with ``c % P == p`` into ``results.part-p-of-P.csv``, and
  the process that finds every part complete writes ``results.csv`` (the file one process
  writes), the summary and the figures.
* Unreachable pairs are reported in the results (``reference = unreachable``), not crashed
  on.  Unconverged pairs stay in the results with ``converged = false`` and are excluded
  from the statistics, as are pairs with a singular straight line (counted apart).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import time

import jax
import numpy as np

from ffjax import solution as fs
from ffjax.atomic import atomic_file
from ffjax.ik import reachable_angles
from ffjax.system import System, preset

BOXES = {
    "planar2": (np.array([0.4, 0.2]), np.array([1.0, 0.8])),  # paper, Section 4
    "lemur4": (np.array([0.6, -0.3, 0.3]), np.array([1.0, 0.1, 0.7])),  # spec §4
}
PAPER = {"planar2": dict(mean_reduction=0.494, min_reduction=0.1967, n=30)}


def columns(system: System) -> list[str]:
    ax = "xyz"[: system.n_task]
    return (["index"] + [f"start_{a}" for a in ax] + [f"goal_{a}" for a in ax]
            + ["reference", "converged", "cost_straight", "cost_optimal", "reduction", "residual", "iterations",
               "peak_torque", "path"])


def random_pairs(system_name: str, n: int, seed: int) -> np.ndarray:
    lo, hi = BOXES[system_name]
    rng = np.random.default_rng(seed)
    pts = rng.uniform(lo, hi, size=(n, 2, lo.shape[0]))
    return pts.reshape(n, -1)


def read_pairs(path: str, system: System) -> np.ndarray:
    ax = "xyz"[: system.n_task]
    need = [f"start_{a}" for a in ax] + [f"goal_{a}" for a in ax]
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in need if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: header must contain {','.join(need)}; missing {missing}")
        rows = []
        for line, row in enumerate(reader, start=2):
            try:
                vals = [float(row[c]) for c in need]
            except (TypeError, ValueError):
                raise ValueError(f"{path}, line {line}: malformed row {row}") from None
            if not np.all(np.isfinite(vals)):
                raise ValueError(f"{path}, line {line}: non-finite value in {row}")
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no pairs")
    return np.asarray(rows)


def reachable_pairs(system: System, pairs: np.ndarray) -> np.ndarray:
    """Whether each row ``[start, goal]`` of ``pairs`` (B, 2 n_task) has a start and a goal
    that :func:`ffjax.ik.inverse_kinematics` reaches (B,)."""
    pairs = np.asarray(pairs, dtype=np.float64)
    k = system.n_task
    if pairs.ndim != 2 or pairs.shape[1] != 2 * k:
        raise ValueError(f"pairs must have shape (B, {2 * k}) for {system.name}, got {pairs.shape}")
    return reachable_angles(system, pairs[:, :k])[1] & reachable_angles(system, pairs[:, k:])[1]


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def solve_chunk(system: System, pairs: np.ndarray, duration: float, config: fs.SingleShooting, chunk: int) -> list[dict]:
    """Solve one chunk of pairs, padded to ``chunk`` lanes, or to the next multiple of the
    local devices, which split it (:mod:`ffjax.devices`); a spatial system's pairs, solved
    one after another, to ``chunk`` only."""
    k = system.n_task
    ok = reachable_pairs(system, pairs)
    recs: list[dict | None] = [None] * len(pairs)
    idx = np.flatnonzero(ok)
    if idx.size:
        sub = pairs[idx]
        ndev = len(jax.local_devices())
        width = chunk if fs.collocates_every_pair(system, config) else -(-chunk // ndev) * ndev
        sub = np.concatenate([sub, np.repeat(sub[:1], width - sub.shape[0], axis=0)])
        starts, goals = sub[:, :k], sub[:, k:]
        x0 = fs.validate_pairs(system, starts, goals, duration)
        sol = fs._solve_batch(system, x0, starts, goals, duration, config, fs.ocp.torque_norm, None)
        for j, d in zip(idx, sol.to_dicts()[: idx.size]):
            recs[j] = d
    for j in np.flatnonzero(~ok):
        recs[j] = dict(reference="unreachable", converged=False, cost_straight=None, cost_optimal=None, reduction=None,
                       residual=None, iterations=0, peak_torque=None, path="none")
    return recs


def summarize(rows: list[dict], system_name: str, wall_s: float, first_chunk_s: float | None, n_solved: int) -> dict:
    """Statistics over every row; the timings cover this run only: ``n_solved`` pairs in
    ``wall_s`` (a resumed study's earlier pairs are in the rows, not in the rate), the first
    chunk's time ``first_chunk_s`` including its compilation."""
    conv = [r for r in rows if r["converged"] == "true"]
    sing = [r for r in rows if r["reference"] == "singular"]
    red = np.array([float(r["reduction"]) for r in conv if r["reduction"] != ""])
    out = dict(
        system=system_name, n=len(rows), n_converged=len(conv), n_unconverged=len(rows) - len(conv),
        n_reference_singular=len(sing), n_unreachable=sum(r["reference"] == "unreachable" for r in rows),
        n_in_statistics=int(red.size),
        mean_reduction=float(red.mean()) if red.size else None,
        min_reduction=float(red.min()) if red.size else None,
        max_reduction=float(red.max()) if red.size else None,
        median_reduction=float(np.median(red)) if red.size else None,
        # Converged extremals costlier than the straight line: local, not global, minima
        # (kept in the statistics; a multi-start would look for a better one).
        n_worse_than_straight=int(np.sum(red < 0)),
        n_neighbour_path=sum(r["path"] == "neighbour" for r in rows),
        n_robust_path=sum(r["path"] == "continuation" for r in rows),
        n_collocation_path=sum(r["path"] == "collocation" for r in rows),
        n_solved_this_run=n_solved, wall_s=wall_s,
        pairs_per_s=n_solved / wall_s if wall_s > 0 and n_solved else None, first_chunk_s=first_chunk_s,
        devices=[str(d) for d in jax.local_devices()],
    )
    if system_name in PAPER:
        out["paper"] = PAPER[system_name]
    return out


def _part_indices(n: int, chunk: int, part: tuple[int, int]) -> list[int]:
    """The pair indices of process ``part[0]`` of ``part[1]``: chunks ``c`` of ``chunk``
    pairs with ``c % part[1] == part[0]``, in order."""
    p, count = part
    return [i for c in range(p, -(-n // chunk), count) for i in range(c * chunk, min((c + 1) * chunk, n))]


def _part_path(out: str, part: tuple[int, int]) -> str:
    return os.path.join(out, "results.csv" if part[1] == 1 else f"results.part-{part[0]}-of-{part[1]}.csv")


def _write_new(path: str, text: str) -> None:
    """Write ``path`` whole or not at all."""
    with atomic_file(path) as fh:
        fh.write(text)


def _ends_a_row(path: str) -> bool:
    """Whether the file's last byte ends a row (every complete row ends with a line break)."""
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() == 0:
            return True
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b"\n"


def _drop_partial_row(path: str) -> None:
    """Cut a last row that was not written to its end (a process killed inside its append)."""
    if not _ends_a_row(path):
        with open(path, "rb+") as fh:
            data = fh.read()
            fh.truncate(data.rfind(b"\n") + 1)


def run_study(*, system_name: str, n: int | None, seed: int, pairs_file: str | None, duration: float, out: str,
              chunk: int = 32, resume: bool = False, quiet: bool = False, steps: int = 200, robust: bool = True,
              fallback: bool = True, neighbours: bool = True, part: tuple[int, int] = (0, 1),
              shooting_method: str = "rk4", shooting_steps: int | None = None) -> dict:
    """The study of spec §5.  ``part = (p, P)``: this process is process ``p`` of ``P``
    (``ffjax study --distributed``): it solves the chunks ``c`` with ``c % P == p`` into
    ``results.part-p-of-P.csv``, and the process that finds every part complete writes
    ``results.csv``, the summary and the figures (the same files as one process writes).
    ``robust``: the continuation and the collocation stage for the pairs single shooting
    misses; ``fallback = False`` keeps the continuation alone (``ffjax study --no-fallback``:
    the stage solves its pairs one after another, on planar2 a few seconds each after about
    5 min of compilation); ``neighbours = False`` (``--no-neighbours``): no robust-mode
    guesses from the chunk's solved pairs (``SingleShooting.neighbour_rounds``), so that
    every pair's result is independent of its chunk.  ``shooting_method``, ``shooting_steps``:
    the root finders' integration (``SingleShooting``; ``--shooting``, ``--shooting-steps``)."""
    system = preset(system_name)
    if (n is None) == (pairs_file is None):
        raise ValueError("give exactly one of --n (random pairs) or --pairs FILE")
    if not (part[1] >= 1 and 0 <= part[0] < part[1]):
        raise ValueError(f"process {part[0]} of {part[1]}: needs 0 <= process < processes")
    pairs = random_pairs(system_name, n, seed) if pairs_file is None else read_pairs(pairs_file, system)
    chunk = max(1, min(chunk, len(pairs)))
    # Without the robust mode single shooting alone (a spatial system still starts from its
    # collocation stage): no continuation and no collocation retry of a failed pair.
    config = fs.SingleShooting(steps=steps, robust=robust, collocation="fallback" if robust and fallback else "spatial",
                               shooting_method=shooting_method, shooting_steps=shooting_steps)
    if not (robust and neighbours) or fs.collocates_every_pair(system, config):  # the rounds that run (a spatial
        config = dataclasses.replace(config, neighbour_rounds=0)  # system's pairs all start from the collocation)
    meta = dict(system=system_name, n=len(pairs), seed=seed if pairs_file is None else None, robust=robust,
                collocation=config.collocation, neighbour_rounds=config.neighbour_rounds,
                pairs_file=os.path.abspath(pairs_file) if pairs_file else None, time=duration, steps=steps, chunk=chunk,
                shooting_method=shooting_method, shooting_steps=fs.shooting_steps(config),
                pairs_digest=float(np.round(np.sum(pairs * np.arange(1, pairs.size + 1).reshape(pairs.shape)), 9)),
                pairs_sha256=hashlib.sha256(np.ascontiguousarray(pairs, dtype="<f8").tobytes()).hexdigest())
    if part[1] > 1:  # the parts are cut by chunks: a resumed part keeps its chunk and process count
        meta["processes"] = part[1]
    os.makedirs(out, exist_ok=True)
    meta_path, res_path = os.path.join(out, "study.json"), _part_path(out, part)
    mine = _part_indices(len(pairs), chunk, part)
    cols = columns(system)
    done_rows: list[dict] = []
    # Another process of the same start may have written study.json already; this
    # process's own results file decides whether it needs --resume.
    meta_exists, res_exists = os.path.exists(meta_path), os.path.exists(res_path)
    shared_start = part[1] > 1 and meta_exists and not res_exists
    if meta_exists or res_exists:
        if not resume and not shared_start:
            raise ValueError(f"{out} already holds a study; use --resume to continue it or choose another --out")
        try:
            with open(meta_path) as fh:
                old = json.load(fh)
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{out}: study.json is missing or corrupt ({err}); refusing to resume") from None
        # The pairs are identified by their digests, not by the file's path: a moved folder
        # resumes.  A folder written before ``pairs_sha256`` or ``collocation`` existed is
        # checked without them (a planar one of those was solved without the fallback stage,
        # one without ``neighbour_rounds`` without the neighbour rounds).
        older = {k for k in ("pairs_sha256", "collocation") if k not in old}
        if "neighbour_rounds" not in old and config.neighbour_rounds:
            raise ValueError(f"{out} was solved without the robust mode's neighbour rounds (before they existed); "
                             f"resume it with --no-neighbours")
        older |= {"neighbour_rounds"} - set(old)
        if "shooting_method" not in old:  # before rk8: RK4 at ``steps``
            old.update(shooting_method="rk4", shooting_steps=old.get("steps"))
        # Another chunk size gives other results where the neighbour rounds take guesses
        # from a lane's chunk.
        skip = ({"chunk"} if part[1] == 1 and not config.neighbour_rounds else set()) | {"pairs_file"} | older
        diff = {k: (old.get(k), v) for k, v in meta.items() if old.get(k) != v and k not in skip}
        if old.get("processes", 1) != part[1]:
            diff["processes"] = (old.get("processes", 1), part[1])
        if diff:
            raise ValueError(f"{out} holds a different study (mismatch in {diff}); refusing to resume")
        if res_exists:
            _drop_partial_row(res_path)
            done_rows = _read_results(res_path, cols, mine)
        else:
            _write_new(res_path, _csv_text(cols))
    else:
        _write_new(meta_path, json.dumps(meta, indent=2))
        _write_new(res_path, _csv_text(cols))

    bar = _progress(len(mine), len(done_rows), quiet)
    t0 = time.perf_counter()
    first_chunk_s = None
    k = system.n_task
    n_before = len(done_rows)
    for lo in range(0, len(mine), chunk):
        block = mine[lo:lo + chunk]  # a chunk: the same pairs in every run (the file holds a prefix of ``mine``)
        left = max(0, n_before - lo)
        if left >= len(block):
            continue
        tc = time.perf_counter()
        # The whole chunk, where a run killed inside its append wrote part of it: a lane
        # that single shooting and the continuation miss may start from a solved pair of
        # its chunk (the robust mode's neighbour rounds), so its result is the uninterrupted
        # run's only with the same companions.  Only the missing rows are appended.
        recs = solve_chunk(system, pairs[block], duration, config, chunk)[left:]
        if first_chunk_s is None:
            first_chunk_s = time.perf_counter() - tc  # compile + solve
        idx = block[left:]
        rows = []
        for i, p, r in zip(idx, pairs[idx], recs):
            vals = [i] + list(p[:k]) + list(p[k:]) + [r["reference"], r["converged"], r["cost_straight"],
                                                          r["cost_optimal"], r["reduction"], r["residual"], r["iterations"],
                                                          r["peak_torque"], r["path"]]
            rows.append([_fmt(float(v)) if isinstance(v, (np.floating,)) else _fmt(v) for v in vals])
        with open(res_path, "a", newline="") as fh:
            csv.writer(fh).writerows(rows)
            fh.flush()
            os.fsync(fh.fileno())
        done_rows.extend(dict(zip(cols, r)) for r in rows)
        bar(len(done_rows), sum(r["converged"] == "true" for r in done_rows))
    wall = time.perf_counter() - t0
    if part[1] == 1:
        all_rows = _read_results(res_path, cols)
    else:
        all_rows = _merge_parts(out, len(pairs), chunk, part[1], cols)
        if all_rows is None:  # another process is still solving its part: it will merge
            summary = summarize(done_rows, system_name, wall, first_chunk_s, len(mine) - n_before)
            summary["merged"] = False
            return summary
    summary = summarize(all_rows, system_name, wall, first_chunk_s, len(mine) - n_before)
    if part[1] > 1:
        # The timings are this (merging) process's; each part's rows are in its own file.
        summary.update(merged=True, processes=part[1])
    _write_new(os.path.join(out, "summary.json"), json.dumps(summary, indent=2))
    try:
        from ffjax.plot import study_figures

        summary["figures"] = study_figures(all_rows, system_name, out)
    except Exception as err:  # figures must never lose the results
        summary["figures_error"] = str(err)
    return summary


def _merge_parts(out: str, n: int, chunk: int, processes: int, cols: list[str]) -> list[dict] | None:
    """Every part's rows in index order, written to ``results.csv``, once every part of
    ``processes`` is complete; ``None`` while one is not.  (Each process checks after its
    own last write, so the last to finish sees every part complete; two that finish
    together both write the same files, each file whole.)"""
    parts = []
    for p in range(processes):
        path = _part_path(out, (p, processes))
        expected = _part_indices(n, chunk, (p, processes))
        if not os.path.exists(path):
            return None
        if not _ends_a_row(path):  # another process inside its append
            return None
        rows = _read_results(path, cols, expected)
        if len(rows) < len(expected):
            return None
        parts.extend(rows)
    rows = sorted(parts, key=lambda r: int(r["index"]))
    _write_new(os.path.join(out, "results.csv"), _csv_text(cols, [[r[c] for c in cols] for r in rows]))
    return rows


def _csv_text(cols: list[str], rows: list[list] = ()) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(cols)
    writer.writerows(rows)
    return buf.getvalue()


def _read_results(path: str, cols: list[str], indices: list[int] | None = None) -> list[dict]:
    """The rows of a results file, checked: its header, full rows, and their indices
    ``0, 1, ...`` (or the leading ones of ``indices``, a part's)."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header != cols:
            raise ValueError(f"{path}: unexpected header {header}; refusing to resume")
        rows = []
        for line, r in enumerate(reader, start=2):
            if len(r) != len(cols):
                raise ValueError(f"{path}, line {line}: corrupt row {r}; refusing to resume")
            rows.append(dict(zip(cols, r)))
    expected = range(len(rows)) if indices is None else indices
    if len(rows) > len(expected):
        raise ValueError(f"{path}: {len(rows)} rows for {len(expected)} pairs; refusing to resume")
    for i, r in enumerate(rows):
        if int(r["index"]) != expected[i]:
            raise ValueError(f"{path}: rows out of order at line {i + 2}; refusing to resume")
    return rows


def _progress(total: int, start: int, quiet: bool):
    import sys

    t0 = time.perf_counter()

    def update(done: int, n_conv: int):
        if quiet:
            return
        el = time.perf_counter() - t0
        rate = (done - start) / el if el > 0 else 0.0
        eta = (total - done) / rate if rate > 0 else float("nan")
        print(f"\r[ffjax study] {done}/{total} pairs  {rate:.2f} pairs/s  converged {n_conv}  ETA {eta:.0f} s",
              end="\n" if done == total else "", file=sys.stderr, flush=True)

    return update
