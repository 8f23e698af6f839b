"""The content-keyed cache of evaluate's jobs: keys follow content, a hit is not run again."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from companion.research import stages
from companion.research.executor import Executor
from companion.research.job_cache import JobCache, session_digest
from companion.research.pipeline import DatasetEntry
from companion.research.settings import TrainSettings


def _session(root: Path, name: str, text: str) -> Path:
    d = root / name
    d.mkdir()
    (d / "ins.000.chunks").write_text(text)
    return d


def test_session_digest_follows_content_not_times_or_derived_caches(tmp_path: Path) -> None:
    d = _session(tmp_path, "a", "frames")
    before = session_digest(d)
    os.utime(d / "ins.000.chunks", (1, 1))  # touched: same bytes
    (d / ".table-0123.npz").write_bytes(b"derived")  # a table cache is not an input
    assert session_digest(d) == before
    (d / "ins.000.chunks").write_text("frameS")
    assert session_digest(d) != before


def test_put_get_round_trip_and_disabled_reads_nothing(tmp_path: Path) -> None:
    model = tmp_path / "m.npz"
    np.savez(model, w=np.arange(3.0))
    cache = JobCache(tmp_path / "cache", code="c")
    key = cache.key({"what": "x"})
    assert cache.get(key) is None
    cache.put(key, {"v": 1.5, "nan": float("nan")}, model)
    hit = cache.get(key)
    assert hit is not None and hit[0]["v"] == 1.5 and np.isnan(hit[0]["nan"])
    assert hit[1] is not None and hit[1].read_bytes() == model.read_bytes()
    assert JobCache(tmp_path / "cache", enabled=False, code="c").get(key) is None
    assert JobCache(tmp_path / "cache", code="other code").key({"what": "x"}) != key


def _job(tmp_path: Path, session: Path, task: str = "final", **kw: Any) -> stages.Job:
    entry = DatasetEntry(session.name, session, "s1", 0.3, "train", "model_comparison")
    out = tmp_path / "work"
    out.mkdir(exist_ok=True)
    return stages.Job(
        label="dnn", task=task, kind="dnn", entries=(entry,), depth_aware=False,
        settings=TrainSettings(**kw), out_dir=str(out), ekf_maxiter=0, ekf_popsize=0,
        progress=False,
    )  # fmt: skip


def _run(job: stages.Job, cache: JobCache) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """``run_cached_jobs`` on one job (``run_jobs`` is faked: no executor is needed)."""
    results, _, reused = stages.run_cached_jobs([job], cast(Executor, None), cache, lambda _k: None)
    return results, reused


def test_a_second_run_reuses_the_job_and_a_change_runs_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ran: list[str] = []

    def fake_run_jobs(jobs: list[stages.Job], executor: object, done: Any) -> dict:
        out = {}
        for j in jobs:
            ran.append(stages.job_key(j))
            path = Path(j.out_dir) / f"{j.label}.npz"
            np.savez(path, w=np.full(2, float(len(ran))))
            out[stages.job_key(j)] = {"label": j.label, "path": str(path), "info": {"x": 1}}
        return out

    monkeypatch.setattr(stages, "run_jobs", fake_run_jobs)
    session = _session(tmp_path, "s1_d03_00", "frames")
    cache = JobCache(tmp_path / "cache", code="c")
    job = _job(tmp_path, session)
    first, reused = _run(job, cache)
    assert ran == ["dnn:final"] and reused == []
    model = Path(first["dnn:final"]["path"])
    written = model.read_bytes()
    model.unlink()  # the work directory's copy is restored from the cache
    again, reused = _run(job, JobCache(tmp_path / "cache", code="c"))
    assert ran == ["dnn:final"] and reused == ["dnn:final"]
    assert again["dnn:final"]["info"] == {"x": 1} and model.read_bytes() == written
    # Other settings, other session bytes, or --no-cache: run again.
    _run(_job(tmp_path, session, seed=1), cache)
    (session / "ins.000.chunks").write_text("other frames")
    _run(job, JobCache(tmp_path / "cache", code="c"))
    off = JobCache(tmp_path / "cache", enabled=False, code="c")
    _run(job, off)
    assert len(ran) == 4
