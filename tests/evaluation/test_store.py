"""ResultStore: durable appends, repair of a torn last line, errors elsewhere, duplicates."""
import contextlib
import errno
import json
import os
import signal
import subprocess
import sys
import warnings

import pytest

from torchprobe.evaluation.store import ResultStore, StoreError, StoreWarning, episode_key


def _row(planner="probing", seed=0, scene="MC", **kw):
    return dict(planner=planner, scene=scene, seed=seed, success=True, time_to_merge=None, **kw)


def test_append_then_load_round_trip(tmp_path):
    store = ResultStore(tmp_path / "sub" / "results.jsonl")
    assert store.load() == [] and store.done_keys() == set()
    rows = [_row(seed=s, phi=[[0.1, 0.2, 0.3]]) for s in range(3)]
    assert store.append(rows) == 3
    assert store.append([]) == 0
    store.append([_row("cc_mpc", 0)])
    assert store.load() == rows + [_row("cc_mpc", 0)]
    assert store.done_keys() == {("probing", "MC", 0), ("probing", "MC", 1), ("probing", "MC", 2),
                                 ("cc_mpc", "MC", 0)}
    text = store.path.read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 4


def test_append_rejects_rows_without_key_and_nan(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    with pytest.raises(ValueError, match="seed"):
        store.append([{"planner": "probing", "scene": "MC"}])
    with pytest.raises(ValueError):  # NaN is not JSON; rows store None instead
        store.append([_row(x=float("nan"))])


@pytest.mark.parametrize("tail", [b'{"planner": "probing", "scene": "MC", "se',  # cut off mid-line
                                  b'{"planner": "probing", "scene": "MC", "seed": 9}',  # complete but no newline
                                  b"\x00\x00\x00\x00\n"])  # a complete line of garbage at the end
def test_truncated_last_line_dropped_and_file_repaired(tmp_path, tail):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=0), _row(seed=1)])
    good = store.path.read_bytes()
    with open(store.path, "ab") as fh:
        fh.write(tail)
    with pytest.warns(StoreWarning, match="last line"):
        rows = store.load()
    assert [r["seed"] for r in rows] == [0, 1]
    assert store.path.read_bytes() == good  # truncated to the last good newline
    # the next append starts on a fresh line
    store.append([_row(seed=2)])
    assert [r["seed"] for r in store.load()] == [0, 1, 2]


def test_append_after_torn_write_does_not_glue_lines(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=0)])
    with open(store.path, "ab") as fh:
        fh.write(b'{"planner": "pro')
    with pytest.warns(StoreWarning):
        store.append([_row(seed=1)])
    assert [r["seed"] for r in store.load()] == [0, 1]


def test_load_without_repair_leaves_the_file_alone(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=0)])
    with open(store.path, "ab") as fh:
        fh.write(b'{"planner": "pro')
    before = store.path.read_bytes()
    assert [r["seed"] for r in store.load(repair=False)] == [0]
    assert store.path.read_bytes() == before


@pytest.mark.parametrize("bad", [b"not json\n", b'["a list"]\n', b'{"planner": "probing"}\n'])
def test_corrupt_middle_line_is_an_error_naming_it(tmp_path, bad):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=0)])
    with open(store.path, "ab") as fh:
        fh.write(bad)
    store_bytes = store.path.read_bytes()
    with open(store.path, "ab") as fh:
        fh.write((json.dumps(_row(seed=2)) + "\n").encode())
    with pytest.raises(StoreError, match="line 2"):
        store.load()
    assert store.path.read_bytes().startswith(store_bytes)  # nothing was removed


def test_duplicates_keep_the_first_and_warn(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=0, value=1), _row(seed=1), _row(seed=0, value=2), _row("cc_mpc", 0)])
    with pytest.warns(StoreWarning, match="1 duplicate"):
        rows = store.load()
    assert [(r["planner"], r["seed"], r.get("value")) for r in rows] == [
        ("probing", 0, 1), ("probing", 1, None), ("cc_mpc", 0, None)]
    assert episode_key(rows[0]) == ("probing", "MC", 0)


def test_fsynced_appends_are_readable_by_another_process(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=s) for s in range(5)])
    code = ("import sys; from torchprobe.evaluation.store import ResultStore; "
            "print(sorted(k[2] for k in ResultStore(sys.argv[1]).done_keys()))")
    out = subprocess.run([sys.executable, "-c", code, str(store.path)], capture_output=True, text=True,
                         timeout=30, check=True).stdout
    assert out.strip() == "[0, 1, 2, 3, 4]"
    # and the other way round: rows another process appended are seen here
    code = ("import sys; from torchprobe.evaluation.store import ResultStore; "
            "ResultStore(sys.argv[1]).append([dict(planner='cc_mpc', scene='MC', seed=7)])")
    subprocess.run([sys.executable, "-c", code, str(store.path)], timeout=30, check=True)
    assert ("cc_mpc", "MC", 7) in store.done_keys()


# --------------------------------------------------------------------------- failed writes


@contextlib.contextmanager
def _file_size_limit(nbytes):
    """Writes past ``nbytes`` fail as on a full disk: a short write, then OSError
    (EFBIG; SIGXFSZ, which would kill the process, ignored). Only in this block."""
    resource = pytest.importorskip("resource")
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)


def test_a_failed_append_names_the_file_and_leaves_the_file_as_it_was(tmp_path):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=s) for s in range(3)])
    before = store.path.read_bytes()
    big = [_row(seed=s, pad="x" * 3000) for s in range(3, 6)]
    with _file_size_limit(len(before) + 4000):  # the first row of the batch fits, the batch does not
        with pytest.raises(OSError) as info:
            store.append(big)
    assert info.value.errno == errno.EFBIG and info.value.filename == str(store.path)
    assert str(store.path) in str(info.value)
    assert store.path.read_bytes() == before  # no part of the failed batch is kept
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to repair
        assert [r["seed"] for r in store.load()] == [0, 1, 2]
    store.append(big)  # space again: the batch goes in whole
    assert [r["seed"] for r in store.load()] == list(range(6))


def test_a_failed_append_that_cannot_be_undone_leaves_only_a_torn_last_line(tmp_path, monkeypatch):
    store = ResultStore(tmp_path / "r.jsonl")
    store.append([_row(seed=0)])
    before = store.path.read_bytes()

    def refuse(fd, size):
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr(os, "ftruncate", refuse)
    with _file_size_limit(len(before) + 40):
        with pytest.raises(OSError, match="r.jsonl"):
            store.append([_row(seed=1, pad="x" * 200)])
    monkeypatch.undo()
    assert len(store.path.read_bytes()) == len(before) + 40  # a cut-off line
    with pytest.warns(StoreWarning, match="last line"):
        assert [r["seed"] for r in store.load()] == [0]
    assert store.path.read_bytes() == before
    store.append([_row(seed=1)])
    assert [r["seed"] for r in store.load()] == [0, 1]


def test_a_results_file_that_cannot_be_opened_names_it(tmp_path):
    (tmp_path / "r.jsonl").mkdir()
    with pytest.raises(IsADirectoryError) as info:
        ResultStore(tmp_path / "r.jsonl").append([_row()])
    assert info.value.filename == str(tmp_path / "r.jsonl")
