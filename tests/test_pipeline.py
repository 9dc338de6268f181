"""The reproduce pipeline's stage cache: a rerun skips finished stages, a killed run resumes where it stopped,
changed settings or upstream results invalidate downstream stages."""

import pytest

from softjax.pipeline import StageCache


def test_stage_cache_resume_and_invalidation(tmp_path):
    calls = []

    def stage(name, value, fail=False):
        def fn():
            calls.append(name)
            if fail:
                raise KeyboardInterrupt  # the run is killed inside this stage
            return value
        return fn

    c = StageCache(tmp_path, "base")
    assert c.run("a", {"x": 1}, stage("a", 1)) == 1
    with pytest.raises(KeyboardInterrupt):
        c.run("b", {}, stage("b", 2, fail=True), deps=("a",))
    assert not list(tmp_path.glob("b-*"))  # nothing half-written
    c2 = StageCache(tmp_path, "base")  # rerun: a is cached, b resumes
    assert c2.run("a", {"x": 1}, stage("a", 1)) == 1
    assert c2.run("b", {}, stage("b", 2), deps=("a",)) == 2
    assert calls == ["a", "b", "b"] and c2.cached == {"a": True, "b": False}
    c3 = StageCache(tmp_path, "base")  # nothing changed: everything cached
    c3.run("a", {"x": 1}, stage("a", 1))
    c3.run("b", {}, stage("b", 2), deps=("a",))
    assert calls == ["a", "b", "b"]
    c4 = StageCache(tmp_path, "base")  # a's settings changed: a and its dependent b recompute
    assert c4.run("a", {"x": 2}, stage("a", 10)) == 10
    assert c4.run("b", {}, stage("b", 20), deps=("a",)) == 20
    assert calls == ["a", "b", "b", "a", "b"]
    c5 = StageCache(tmp_path, "other-source")  # new code (source hash in the base key): recompute
    c5.run("a", {"x": 2}, stage("a", 10))
    assert calls[-1] == "a"


def test_stage_cache_recomputes_a_result_whose_file_is_gone(tmp_path):
    """``valid``: the snapshot stage's result names a file that the pipeline removes after the POD; when the
    reduction must be recomputed, the snapshots are made again instead of failing on a missing file."""
    f = tmp_path / "snaps.h5"
    calls = []

    def make():
        calls.append(1)
        f.write_bytes(b"x")
        return {"path": str(f)}

    c = StageCache(tmp_path / "cache", "base")
    ok = lambda r: (tmp_path / "snaps.h5").is_file()  # noqa: E731
    c.run("snapshots", {}, make, valid=ok)
    c.run("snapshots", {}, make, valid=ok)
    assert calls == [1] and c.cached["snapshots"]
    f.unlink()
    c.run("snapshots", {}, make, valid=ok)
    assert calls == [1, 1] and not c.cached["snapshots"] and f.is_file()


def test_stage_cache_does_not_count_a_nested_stage_twice(tmp_path):
    import time

    c = StageCache(tmp_path, "base")

    def inner():
        time.sleep(0.2)
        return 1

    def outer():
        c.run("inner", {}, inner)
        time.sleep(0.1)
        return 2

    t = time.perf_counter()
    c.run("outer", {}, outer)
    total = time.perf_counter() - t
    # each stage reports its own time; together they are the elapsed time, not more (sleeps may overshoot)
    assert c.timings["inner"] >= 0.2 and c.timings["outer"] >= 0.1
    assert c.timings["inner"] + c.timings["outer"] <= total + 1e-6
