"""Files the server reads: regular files only, bounded in size and nesting, off the event loop.

Issue 19, item 5: a FIFO in place of the user presets file hung the whole main port (every
request, the main port's e-stop too), a 43 MB file cost ~670 ms per request and
``'[' * 100000 + ']' * 100000`` was a 500. The reader (:mod:`pam_control.safeio`) is tested on
its own first; then a real ``pam-control serve`` (its own loop process) gets each bad file in
place of its presets file and must answer promptly, name the file and the bound, and keep
``/healthz`` and ``POST /api/estop`` answering; a normal file still works, and the loop process
reads no file when an experiment names a user preset (its ``/proc/PID/io`` read count).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
import pytest

from pam_control.controllers import PRESETS, GainError, config_from_dict
from pam_control.safeio import (
    MAX_BYTES,
    MAX_DEPTH,
    FileRefusedError,
    json_depth,
    read_json,
    read_off_loop,
    read_regular,
)
from pam_control.scenario import Experiment, ExperimentError
from pam_control.userpresets import FILE_FORMAT, PresetsFileError, read_entries, resolve_preset
from server.user_presets import UserPresets, presets_path

if TYPE_CHECKING:
    from conftest import LiveServer

MINE = {"type": "asmc", "mode": "paper", "k_sw": 0.3, "alpha": 0.2, "phi": 0.01}
#: The issue's nesting bomb.
DEEP = "[" * 100_000 + "]" * 100_000
#: A bound on waiting for a reply: generous (a loaded machine), never a timing assertion.
WAIT_S = 30.0


def presets_doc(**extra: Any) -> dict[str, Any]:
    """A presets file holding ``mine`` (and ``extra`` top-level keys, which readers ignore)."""
    entry = {"name": "mine", "description": "", "body": MINE, "saved_at": ""}
    return {"format": FILE_FORMAT, "presets": [entry], **extra}


def _release(fifo: Path) -> None:
    """Unblock a reader stuck on ``fifo`` (the code before the fix): a writer comes and goes."""
    with contextlib.suppress(OSError):
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))


def bounded(fn: Callable[[], Any], fifo: Path) -> Any:
    """``fn()`` on a thread, waited for at most :data:`WAIT_S`: a read blocked on ``fifo`` fails
    the test (and is released) instead of hanging it."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(WAIT_S)
    if t.is_alive():
        _release(fifo)
        t.join(WAIT_S)
        pytest.fail(f"the read blocked on {fifo} for {WAIT_S} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


# -- the reader --------------------------------------------------------------------------------


def test_a_regular_file_is_read_whole_with_its_stat(tmp_path: Path) -> None:
    f = tmp_path / "a.json"
    f.write_bytes(b'{"a": 1}')
    data, st = read_regular(f)
    assert data == b'{"a": 1}'
    assert (st.st_size, st.st_ino) == (8, f.stat().st_ino)
    assert read_json(f)[0] == {"a": 1}
    with pytest.raises(FileNotFoundError):
        read_regular(tmp_path / "absent.json")


def test_a_fifo_a_directory_and_a_device_are_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)  # no writer: a plain open() would block here for ever
    with pytest.raises(FileRefusedError, match=r"fifo\.json is a FIFO: only regular files") as e:
        read_regular(fifo, what="presets file")
    assert e.value.path == str(fifo) and str(e.value).startswith("presets file ")
    with pytest.raises(FileRefusedError, match="is a directory"):
        read_regular(tmp_path)
    with pytest.raises(FileRefusedError, match="is a character device"):
        read_regular("/dev/zero")  # never ends: refused before a byte is read
    link = tmp_path / "link.json"
    link.symlink_to(fifo)  # a link is followed, to what it names
    with pytest.raises(FileRefusedError, match="is a FIFO"):
        read_json(link)


def test_the_size_cap_names_the_file_and_the_bound(tmp_path: Path) -> None:
    f = tmp_path / "big.json"
    f.write_bytes(b" " * 100)
    assert read_regular(f, max_bytes=100)[0] == b" " * 100
    with pytest.raises(FileRefusedError, match=r"big.json holds 100 bytes: at most 99 bytes"):
        read_regular(f, max_bytes=99)
    f.write_bytes(b"[" + b" " * MAX_BYTES + b"]")
    with pytest.raises(FileRefusedError, match=f"at most {MAX_BYTES} bytes are read"):
        read_json(f)


@pytest.mark.parametrize(
    ("value", "depth"),
    [
        (1, 0),
        ("[[[", 0),
        ([], 1),
        ({"a": 1}, 1),
        ({"a": [1, {"b": []}]}, 4),
        ([[], [[[]]], {}], 4),
    ],
)
def test_json_depth(value: Any, depth: int) -> None:
    assert json_depth(value) == depth


def test_the_nesting_cap_counts_arrays_and_objects_not_brackets_in_strings(
    tmp_path: Path,
) -> None:
    f = tmp_path / "deep.json"
    f.write_text("[" * MAX_DEPTH + "]" * MAX_DEPTH)
    assert json_depth(read_json(f)[0]) == MAX_DEPTH
    f.write_text("[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1))
    with pytest.raises(FileRefusedError, match=f"deep.json nests deeper than {MAX_DEPTH} levels"):
        read_json(f)
    f.write_text(DEEP)  # the parser's own RecursionError, refused the same way
    with pytest.raises(FileRefusedError, match=f"nests deeper than {MAX_DEPTH} levels"):
        read_json(f)
    f.write_text(json.dumps({"s": "[" * 1000 + "{" * 1000}))
    assert read_json(f)[0]["s"].startswith("[[[")
    f.write_text('{"a": [1, 2}')
    with pytest.raises(ValueError, match="Expecting"):
        read_json(f)
    f.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(ValueError, match="utf-8"):
        read_json(f)


def test_read_off_loop_keeps_the_event_loop_running_and_bounds_the_wait(tmp_path: Path) -> None:
    release = threading.Event()

    def stuck() -> str:
        release.wait(WAIT_S)  # a file system that does not answer
        return "late"

    async def main() -> tuple[int, str]:
        ticks = 0

        async def other() -> None:
            nonlocal ticks
            while not release.is_set():
                ticks += 1
                await asyncio.sleep(0.001)

        task = asyncio.create_task(other())
        try:
            with pytest.raises(FileRefusedError, match=r"p\.json was not read within 0\.2 s"):
                await read_off_loop(stuck, path=tmp_path / "p.json", timeout_s=0.2)
            f = tmp_path / "ok.json"
            f.write_text("[1]")
            value, _st = await read_off_loop(read_json, f, path=f)
            return ticks, json.dumps(value)
        finally:
            release.set()
            await task

    ticks, got = asyncio.run(main())
    assert got == "[1]"
    assert ticks > 0  # the loop ran other work while the read waited


# -- the presets file ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "text"),
    [
        ("fifo", "is a FIFO: only regular files are read"),
        (json.dumps(presets_doc(pad="x" * MAX_BYTES)), f"at most {MAX_BYTES} bytes"),
        (DEEP, f"nests deeper than {MAX_DEPTH} levels"),
        ("[" * 40 + "]" * 40, f"nests deeper than {MAX_DEPTH} levels"),
        ("{ not json", "is not JSON"),
    ],
)
def test_a_bad_presets_file_is_a_presets_file_error_naming_it(
    tmp_path: Path, content: str, text: str
) -> None:
    f = tmp_path / "runs.presets.json"
    if content == "fifo":
        os.mkfifo(f)
    else:
        f.write_text(content)
    body = {"controller": {"preset": "mine"}, "reference": {"kind": "constant"}, "duration_s": 1}
    for read in (lambda: read_entries(f), UserPresets(f).read_all):
        with pytest.raises(PresetsFileError, match=text) as e:
            bounded(read, f)
        assert str(f) in str(e.value) and "left as it is" in str(e.value)
    with pytest.raises(ExperimentError, match="readable presets file"):
        bounded(lambda: Experiment.from_dict(body, presets_file=f), f)


def test_the_presets_file_bounds_are_the_readers() -> None:
    from pam_control import userpresets

    assert (userpresets.MAX_FILE_BYTES, userpresets.MAX_FILE_DEPTH) == (MAX_BYTES, MAX_DEPTH)


def test_presets_already_read_resolve_without_a_file(tmp_path: Path) -> None:
    cfg = config_from_dict(MINE, whole=True)
    assert resolve_preset("mine", {"mine": cfg}) == (cfg, "user")
    assert resolve_preset("paper", {}) == (PRESETS["paper"].config, "built-in")
    with pytest.raises(GainError, match=r"one of 'hardware'.*'mine'.*user presets given"):
        resolve_preset("nobody", {"mine": cfg})
    body = {"controller": {"preset": "mine"}, "reference": {"kind": "constant"}, "duration_s": 1}
    exp = Experiment.from_dict(body, presets_file={"mine": cfg})
    assert (exp.preset, exp.controller) == ("mine", cfg)


def test_the_async_store_reads_and_writes_off_the_loop(tmp_path: Path) -> None:
    store = UserPresets(tmp_path / "runs.presets.json")

    async def main() -> list[str]:
        await store.save_async("mine", config_from_dict(MINE, whole=True), "A")
        await store.save_async("two", PRESETS["safe"].config)
        assert await store.delete_async("two") and not await store.delete_async("two")
        return [p.name for p in await store.read_all_async()]

    assert asyncio.run(main()) == ["mine"]
    store.path.unlink()
    os.mkfifo(store.path)
    with pytest.raises(PresetsFileError, match="is a FIFO"):
        bounded(lambda: asyncio.run(store.read_all_async()), store.path)
    with pytest.raises(PresetsFileError, match="is a FIFO"):
        bounded(lambda: asyncio.run(store.save_async("x", PRESETS["safe"].config)), store.path)
    assert store.path.is_fifo()  # never overwritten


# -- a real server ---------------------------------------------------------------------------------


def _presets_file(srv: LiveServer) -> Path:
    return presets_path(srv.env["PAM_DB"])


def test_a_fifo_in_place_of_the_presets_file_never_blocks_the_main_port(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "arx")
    fifo = _presets_file(srv)
    os.mkfifo(fifo)

    def call(method: str, path: str, body: Any = None) -> httpx.Response:
        with httpx.Client(base_url=srv.base_url, timeout=WAIT_S) as c:
            return c.request(method, path, json=body)

    try:
        with ThreadPoolExecutor(4) as pool:
            # Two reads of the FIFO in flight, then the main port's health and e-stop.
            lists = [pool.submit(call, "GET", "/api/controller/presets") for _ in range(2)]
            health = pool.submit(call, "GET", "/healthz")
            stop = pool.submit(call, "POST", "/api/estop")
            assert health.result().status_code == 200
            r = stop.result()
            assert r.status_code == 200, r.text
            for f in lists:
                got = f.result()
                assert got.status_code == 200, got.text
                listed = got.json()
                assert [p["name"] for p in listed["presets"]] == list(PRESETS)
                assert str(fifo) in listed["problem"] and "is a FIFO" in listed["problem"]
        r = call("PUT", "/api/controller", {"preset": "mine"})
        assert r.status_code == 503, r.text
        assert str(fifo) in r.json()["message"] and "only regular files" in r.json()["message"]
        r = call("POST", "/api/controller/presets", {"name": "x", "from_current": True})
        assert r.status_code == 503 and "is a FIFO" in r.json()["message"], r.text
        assert fifo.is_fifo()  # left as it is
        assert call("GET", "/healthz").status_code == 200
    finally:
        _release(fifo)


@pytest.mark.parametrize(
    ("content", "bound"),
    [
        (json.dumps(presets_doc(pad="x" * (2 * MAX_BYTES))), f"{MAX_BYTES} bytes"),
        (DEEP, f"deeper than {MAX_DEPTH} levels"),
    ],
    ids=["oversize", "deep"],
)
def test_an_oversize_or_deep_presets_file_is_a_clear_error_not_a_500(
    live_server_factory: Callable[..., LiveServer], content: str, bound: str
) -> None:
    srv = live_server_factory("--plant", "arx")
    path = _presets_file(srv)
    path.write_text(content)
    exp = {
        "controller": {"preset": "mine"},
        "reference": {"kind": "constant", "amplitude_deg": 0.0},
        "duration_s": 0.5,
        "events": [],
    }
    with httpx.Client(base_url=srv.base_url, timeout=WAIT_S) as c:
        listed = c.get("/api/controller/presets")
        assert listed.status_code == 200, listed.text
        assert str(path) in listed.json()["problem"] and bound in listed.json()["problem"]
        r = c.put("/api/controller", json={"preset": "mine"})
        assert r.status_code == 503, r.text
        assert str(path) in r.json()["message"] and bound in r.json()["message"]
        r = c.post("/api/experiments", json=exp)
        assert r.status_code == 422, r.text
        msg = r.json()["message"]
        assert "controller.preset" in msg and str(path) in msg and bound in msg
        r = c.post("/api/tune", json={"preset": "mine"})
        assert r.status_code == 422 and str(path) in r.json()["message"], r.text
        assert c.post("/api/estop").status_code == 200
        assert c.get("/api/controller").json()["preset"] == "hardware"  # nothing changed


def _rchar(pid: int) -> int:
    """Bytes process ``pid`` has read through read(2) and friends (``/proc/PID/io``)."""
    text = Path(f"/proc/{pid}/io").read_text()
    return int(next(x.split()[1] for x in text.splitlines() if x.startswith("rchar:")))


def test_a_normal_presets_file_still_works_and_the_loop_process_reads_no_file(
    live_server_factory: Callable[..., LiveServer],
) -> None:
    srv = live_server_factory("--plant", "arx")
    path = _presets_file(srv)
    exp: dict[str, Any] = {
        "controller": {"preset": "hardware"},
        "reference": {"kind": "constant", "amplitude_deg": 0.0},
        "duration_s": 0.2,
        "events": [],
    }
    with httpx.Client(base_url=srv.base_url, timeout=WAIT_S) as c:
        saved = c.post("/api/controller/presets", json={"name": "two", "from_current": True})
        assert saved.status_code == 201, saved.text
        assert c.delete("/api/controller/presets/two").status_code == 204
        # The server's writer keeps only format and presets: a file near the cap is written
        # by hand (a reader ignores other keys), so that a read of it shows in a read count.
        pad = "x" * (MAX_BYTES - 4096)
        path.write_text(json.dumps(presets_doc(pad=pad)))
        assert path.stat().st_size <= MAX_BYTES
        names = [p["name"] for p in c.get("/api/controller/presets").json()["presets"]]
        assert names == [*PRESETS, "mine"]
        out = c.put("/api/controller", json={"preset": "mine"})
        assert out.status_code == 200 and out.json()["k_sw"] == 0.3, out.text

        def ended() -> bool:
            cur = c.get("/api/experiments/current").json()["experiment"]
            return cur is not None and cur["state"] == "ended"

        # A first experiment with a built-in preset: whatever the loop process loads on its
        # first experiment is loaded before the count.
        assert c.post("/api/experiments", json=exp).status_code == 200
        assert _wait(ended)
        pid = int(c.get("/api/loop").json()["pid"])
        before = _rchar(pid)
        exp["controller"] = {"preset": "mine"}
        r = c.post("/api/experiments", json=exp)
        assert r.status_code == 200, r.text
        assert _wait(ended)
        read = _rchar(pid) - before
        ctl = c.get("/api/controller").json()
        assert (ctl["preset"], ctl["k_sw"], ctl["mode"]) == ("mine", 0.3, "paper")
    # The file is ~1 MB: a loop process that read it would have read at least that much.
    assert read < len(pad) // 2, f"the loop process read {read} bytes"


def _wait(cond: Callable[[], bool]) -> bool:
    from conftest import wait_until

    return wait_until(cond, WAIT_S)


def test_the_store_reads_a_changed_file_again_and_an_unchanged_one_from_memory(
    tmp_path: Path,
) -> None:
    store = UserPresets(tmp_path / "runs.presets.json")
    store.save("mine", config_from_dict(MINE, whole=True))
    first = store.read_all()
    again = store.read_all()
    assert again == first and again[0] is first[0]  # the same objects: not read again
    store.save("two", PRESETS["safe"].config)  # a save replaces the file
    assert [p.name for p in store.read_all()] == ["mine", "two"]
    doc = json.loads(store.path.read_text())
    doc["presets"][0]["description"] = "edited in place, by hand"
    store.path.write_text(json.dumps(doc))  # same inode, another size
    assert store.read_all()[0].description == "edited in place, by hand"
    store.path.unlink()
    assert store.read_all() == []
    os.mkfifo(store.path)
    with pytest.raises(PresetsFileError, match="is a FIFO"):
        bounded(store.read_all, store.path)
