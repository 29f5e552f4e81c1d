"""The paper's units, their cache and the process-pool scheduler.

A *unit* (one system and seed, or the cost table) is computed by ``experiments.paper`` in a fresh
process and cached under OUT/cache as ``<unit>.json``, keyed by the unit and its settings
(``unit_key``), with the hash of every source file of systems/, train/ and certify/ the unit ran
(``loaded_sources``): an entry is reused only while all of them are unchanged (``load_entry``).
``run_units`` computes the units that are not cached, ``jobs`` at a time, each in a fresh worker
process of ``adaptcert.executors`` (a local process pool, or Ray: no shared file system is assumed,
a unit's files come back to the driver and a unit that reads another's outputs (``paper.NEEDS``)
runs after it, with those files sent along).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import pathlib
import sys
import time

import adaptcert.executors as executors
from adaptcert.plumbing import sha256, write_text
from experiments.paper import EXPECTED, NEEDS, RUNNERS, SYSTEMS, Unit, unit_settings

ROOT = pathlib.Path(__file__).resolve().parent.parent
FINGERPRINT_DIRS = ("systems", "train", "certify")




def _file_hash(rel: str) -> str | None:
    """The first 16 hex digits of a source file's sha256 (None when it cannot be read)."""
    try:
        return sha256(ROOT / rel)[:16]
    except OSError:
        return None


def loaded_sources() -> dict[str, str]:
    """{path: hash} of every module of FINGERPRINT_DIRS this process has imported: what a
    unit's result depends on, checked again before a cached result is reused."""
    out = {}
    for mod in list(sys.modules.values()):
        f = getattr(mod, "__file__", None)
        if not f:
            continue
        try:
            rel = pathlib.Path(f).resolve().relative_to(ROOT)
        except ValueError:
            continue
        if rel.parts[0] in FINGERPRINT_DIRS:
            out[str(rel)] = _file_hash(str(rel))
    return dict(sorted(out.items()))


def tree_sources(dirs: tuple[str, ...] = FINGERPRINT_DIRS) -> dict[str, str]:
    """{path: hash} of every source file of ``dirs`` (for units whose work runs in subprocesses)."""
    return {str(f.relative_to(ROOT)): _file_hash(str(f.relative_to(ROOT)))
            for d in dirs for f in sorted((ROOT / d).rglob("*.py"))}


def unit_key(unit: Unit) -> str:
    """Hash of the unit and its settings (the code it ran is checked separately, file by file)."""
    blob = json.dumps({"unit": dataclasses.asdict(unit), "settings": unit_settings(unit)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def plan(system: str, seeds: list[int], quick: bool) -> list[Unit]:
    """The units of one run: ``system`` (or "all", with the cost table) for each seed, the pendulum's
    RoA units after it, its RoA-growth unit (first seed) and certified-adaptation units, and the difficulty sweeps (pendulum, UAV) per seed."""
    systems_ = SYSTEMS if system == "all" else (system,)
    units = [Unit(s, seed, quick) for s in systems_ for seed in seeds]
    units += [Unit("pendulum_roa", seed, quick) for seed in seeds if "pendulum" in systems_]
    if "pendulum" in systems_:
        units.append(Unit("pendulum_growth", seeds[0], quick))
        units += [Unit("pendulum_certified", seed, quick) for seed in seeds]
    units += [Unit(f"{s}_sweep", seed, quick) for s in ("pendulum", "uav") if s in systems_ for seed in seeds]
    if system == "all":
        units.append(Unit("cost", None, quick))
    return units


def _work(workdir: pathlib.Path, unit: Unit, key: str, upstream: str | None) -> dict:
    """Worker (a fresh process, ``adaptcert.executors``): compute one unit in ``workdir`` (which holds
    its upstream unit's entry and files) and write its entry there as ``<unit>.json``; the driver
    copies every file written into the cache. Returns the entry."""
    inputs = {p.name for p in workdir.iterdir()}
    before = tree_sources()  # the code as this process imports it (one fresh process per unit)
    t0 = time.perf_counter()
    result = RUNNERS[unit.system](unit, workdir)
    seconds = time.perf_counter() - t0
    after = tree_sources()
    # the cost unit's subprocesses (train.cost) use systems/ and train/
    used = tree_sources(("systems", "train")) if unit.system == "cost" else loaded_sources()
    # a file edited while the unit ran gets no hash, so the entry is never reused
    sources = {f: (before.get(f) if before.get(f) == after.get(f) else None) for f in used}
    files = sorted(p.name for p in workdir.iterdir() if p.is_file() and p.name not in inputs)
    entry = {"unit": dataclasses.asdict(unit), "key": key, "upstream": upstream, "sources": sources, "seconds": seconds,
             "result": result, "files": files,
             "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")}
    write_text(workdir / f"{unit.name}.json", json.dumps(entry, indent=1, default=str))
    return entry


def _upstream(unit: Unit) -> Unit | None:
    """The unit whose outputs ``unit`` reads (``paper.NEEDS``), or None."""
    return Unit(NEEDS[unit.system], unit.seed, unit.quick) if unit.system in NEEDS else None


def load_entry(cache: pathlib.Path, unit: Unit) -> dict | None:
    """The cached entry if its settings, the code it ran (file by file) and its upstream unit are unchanged."""
    try:
        entry = json.loads((cache / f"{unit.name}.json").read_text())
    except (OSError, ValueError):
        return None
    if entry.get("key") != unit_key(unit):
        return None
    if any(h is None or _file_hash(f) != h for f, h in entry.get("sources", {}).items()):
        return None
    up = _upstream(unit)
    if up is not None:
        up_entry = load_entry(cache, up)
        if up_entry is None or up_entry.get("finished") != entry.get("upstream"):
            return None
    return entry


def _inputs(cache: pathlib.Path, unit: Unit) -> dict[str, bytes]:
    """What a unit's worker needs from the cache (no shared file system): its upstream's entry and files."""
    up = _upstream(unit)
    if up is None:
        return {}
    entry = json.loads((cache / f"{up.name}.json").read_text())
    names = entry.get("files") or [p.name for p in cache.glob(f"{up.name}_*") if p.is_file()]
    return {f"{up.name}.json": (cache / f"{up.name}.json").read_bytes(), **{n: (cache / n).read_bytes() for n in names}}


def run_units(units: list[Unit], cache: pathlib.Path, jobs: int, force: bool, log,
              executor: executors.ExecutorSettings | None = None) -> dict[str, dict]:
    """Compute the units not cached (all with ``force``), ``jobs`` at a time, one fresh process per
    unit (``executor``: a local process pool by default, or Ray); ``log`` gets the plan, the expected
    time and each finished unit. A unit that fails is logged and the others finish (a unit that reads
    its outputs is skipped). Returns every unit's cache entry (None where it could not be loaded)."""
    ex = executors.check(dataclasses.replace(executor or executors.ExecutorSettings(), workers=jobs))
    todo = [u for u in units if force or load_entry(cache, u) is None]
    # a unit whose upstream is recomputed is recomputed too
    names = {u.name for u in todo}
    todo += [u for u in units if u not in todo and _upstream(u) is not None and _upstream(u).name in names]
    cached = len(units) - len(todo)
    est = sum(EXPECTED[u.quick][u.system] for u in todo)
    log(f"{len(units)} units: {cached} cached, {len(todo)} to compute; expected about {est / max(1, min(jobs, len(todo) or 1)) / 60:.0f} min "
        f"with {jobs} job(s) ({est / 60:.0f} min of one core)")
    if not todo:
        return {u.name: load_entry(cache, u) for u in units}
    waiting = [u for u in todo if _upstream(u) is not None and _upstream(u) in todo]
    by_name = {u.name: u for u in todo}
    progress = executors.Estimate([executors.Job(u.name, _work, expected=EXPECTED[u.quick][u.system]) for u in todo], jobs)
    failed: list[str] = []
    with executors.Pool(ex) as pool:
        def submit(u: Unit) -> None:
            up = _upstream(u)
            up_stamp = None if up is None else json.loads((cache / f"{up.name}.json").read_text())["finished"]
            pool.submit(executors.Job(u.name, _work, (u, unit_key(u), up_stamp), _inputs(cache, u)))

        for u in todo:
            if u not in waiting:
                submit(u)
        while len(pool):
            outcome = pool.next_done()
            u = by_name[outcome.name]
            log(progress.finished(outcome))
            if outcome.ok:
                executors.save_files(outcome, cache)
                if load_entry(cache, u) is None:  # e.g. a cluster worker that runs other code than this checkout
                    outcome.error = "its source files differ from this checkout's (hash check); the entry will not be reused"
                    log(f"{u.name}: {outcome.error}")
            if not outcome.ok:
                failed.append(u.name)
                log(outcome.detail.rstrip())
            for w in [w for w in waiting if _upstream(w) == u]:
                waiting.remove(w)
                if outcome.ok:
                    submit(w)
                else:
                    failed.append(w.name)
                    log(f"{w.name} skipped: it reads {u.name}, which failed")
    if failed:
        log(f"failed: {', '.join(failed)}")
    return {u.name: load_entry(cache, u) for u in units}
