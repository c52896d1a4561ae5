"""Reading a file the program did not write itself: regular files only, bounded, off the event loop.

Every file the server reads while it serves a request (today the user presets file; see
docs/server.md, *Files the server reads*) goes through this module, so that no file can hang a
request, stall the event loop or turn into a 500:

- :func:`read_regular` opens with ``O_NONBLOCK`` and checks ``fstat`` before reading, so a FIFO,
  a device or a directory put where the file should be is refused at once (a plain ``open`` of a
  FIFO blocks until a writer comes, and ``/dev/zero`` never ends), and reads at most
  ``max_bytes`` (:data:`MAX_BYTES`, 1 MiB, by default).
- :func:`read_json` also bounds the nesting (:data:`MAX_DEPTH`): ``'[' * 100000`` raises a
  ``RecursionError`` in the parser, and a deep document breaks whatever walks it afterwards.
- :func:`read_off_loop` runs such a read on a small pool of its own threads, with a timeout, so
  an ``async`` route never waits on the disk and a stuck file system costs a 503, not a hang.

Every refusal is a :class:`FileRefusedError` naming the file and the bound it broke. The module
imports nothing of the package: any layer may use it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import json
import os
import stat
import threading
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = [
    "MAX_BYTES",
    "MAX_DEPTH",
    "READ_TIMEOUT_S",
    "FileRefusedError",
    "json_depth",
    "read_json",
    "read_off_loop",
    "read_regular",
]

#: The largest file read, in bytes (1 MiB): a presets file of 100 presets is about 30 KB.
MAX_BYTES = 1 << 20
#: The deepest JSON nesting accepted (arrays and objects); a presets file nests 4 deep.
MAX_DEPTH = 32
#: How long an ``async`` caller waits for a read (s) before it gives up with a refusal.
READ_TIMEOUT_S = 5.0
#: Threads reading files for :func:`read_off_loop` (a stuck read holds one; the others go on).
READ_THREADS = 4

_T = TypeVar("_T")

_KINDS = (
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


class FileRefusedError(OSError):
    """A file that is not read: not a regular file, too large, too deeply nested, or too slow.

    Parameters
    ----------
    path : path-like
        The file.
    problem : str
        What is wrong and the bound it breaks ("is a FIFO: only regular files are read").
    what : str
        What the file is, for the message ("presets file").

    Attributes
    ----------
    path : str
        The file.
    problem : str
        As given.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str, what: str = "file") -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{what} {self.path} {problem}")

    def __str__(self) -> str:
        return str(self.args[0])


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def read_regular(
    path: str | os.PathLike[str], *, max_bytes: int = MAX_BYTES, what: str = "file"
) -> tuple[bytes, os.stat_result]:
    """The bytes of the regular file ``path`` (at most ``max_bytes``) and its ``fstat``.

    The open never blocks: ``O_NONBLOCK`` (a FIFO opens at once, without a writer) and the file
    is then checked to be a regular one before anything is read. A symbolic link is followed.

    Parameters
    ----------
    path : path-like
        The file.
    max_bytes : int
        The largest size read (bytes); a larger file is refused before it is read.
    what : str
        What the file is, for the messages ("presets file").

    Returns
    -------
    (bytes, os.stat_result)
        The content, and the ``fstat`` of the file read (``st_mtime_ns``, ``st_size`` and
        ``st_ino`` tell a later version apart).

    Raises
    ------
    FileNotFoundError
        There is no such file.
    FileRefusedError
        Not a regular file (a FIFO, a directory, a device), or larger than ``max_bytes``.
    OSError
        The file cannot be opened or read (permissions, I/O error).

    Examples
    --------
    >>> import os, tempfile
    >>> d = tempfile.mkdtemp()
    >>> os.mkfifo(os.path.join(d, "p"))
    >>> try:
    ...     read_regular(os.path.join(d, "p"), what="presets file")
    ... except FileRefusedError as exc:
    ...     print(exc.problem)
    is a FIFO: only regular files are read
    """
    flags = os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0)
    fd = os.open(path, flags)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileRefusedError(
                path, f"is {_kind(st.st_mode)}: only regular files are read", what
            )
        if st.st_size > max_bytes:
            raise FileRefusedError(
                path, f"holds {st.st_size} bytes: at most {max_bytes} bytes are read", what
            )
        chunks: list[bytes] = []
        got = 0
        while got <= max_bytes:  # the file may grow between fstat and read: bound the read too
            chunk = os.read(fd, max_bytes + 1 - got)
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        if got > max_bytes:
            raise FileRefusedError(
                path, f"holds more than {max_bytes} bytes: at most {max_bytes} bytes are read", what
            )
        return b"".join(chunks), st
    finally:
        os.close(fd)


def json_depth(value: Any, limit: int | None = None) -> int:
    """The nesting depth of a parsed JSON value: 0 for a scalar, 1 for ``[]`` or ``{"a": 1}``.

    Iterative (a deep value cannot exhaust the stack); with ``limit`` it stops at the first
    container deeper than ``limit`` and returns that depth.

    Examples
    --------
    >>> json_depth({"a": [1, {"b": []}]})
    4
    """
    deepest = 0
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            items: Any = v.values()
        elif isinstance(v, list):
            items = v
        else:
            continue
        deepest = max(deepest, d)
        if limit is not None and d > limit:
            return d
        stack.extend((x, d + 1) for x in items if isinstance(x, dict | list))
    return deepest


def read_json(
    path: str | os.PathLike[str],
    *,
    max_bytes: int = MAX_BYTES,
    max_depth: int = MAX_DEPTH,
    what: str = "file",
) -> tuple[Any, os.stat_result]:
    """The parsed JSON of the regular file ``path`` (UTF-8), bounded in size and in nesting.

    Parameters
    ----------
    path : path-like
        The file.
    max_bytes : int
        As :func:`read_regular`.
    max_depth : int
        The deepest nesting of arrays and objects accepted (see :func:`json_depth`).
    what : str
        What the file is, for the messages.

    Returns
    -------
    (object, os.stat_result)
        The value, and the ``fstat`` of the file read.

    Raises
    ------
    FileNotFoundError, FileRefusedError, OSError
        As :func:`read_regular`; FileRefusedError also for a nesting deeper than ``max_depth``.
    ValueError
        Not UTF-8, or not JSON (``json.JSONDecodeError``; ``UnicodeDecodeError``).
    """
    data, st = read_regular(path, max_bytes=max_bytes, what=what)
    text = data.decode("utf-8")
    deep = FileRefusedError(
        path, f"nests deeper than {max_depth} levels: at most {max_depth} are read", what
    )
    try:
        value = json.loads(text)
    except RecursionError:
        raise deep from None
    if json_depth(value, max_depth) > max_depth:
        raise deep
    return value, st


_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _executor() -> concurrent.futures.ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(
                max_workers=READ_THREADS, thread_name_prefix="pam-file-read"
            )
        return _pool


async def read_off_loop(
    fn: Callable[..., _T],
    *args: Any,
    path: str | os.PathLike[str],
    what: str = "file",
    timeout_s: float = READ_TIMEOUT_S,
    doing: str = "read",
) -> _T:
    """``fn(*args)`` (a function that reads ``path``) on a file-reading thread, with a timeout.

    The event loop goes on meanwhile. The threads are this module's own (:data:`READ_THREADS`),
    so a read that never ends cannot take the default executor's threads.

    Parameters
    ----------
    fn : callable
        The reading function (for example :func:`read_json` or a parser built on it).
    *args
        Its arguments.
    path : path-like
        The file it reads, for the message of a timeout.
    what : str
        What the file is, for that message.
    timeout_s : float
        How long to wait (s).
    doing : str
        What ``fn`` does to the file, for that message ("read", "written").

    Returns
    -------
    object
        What ``fn`` returns.

    Raises
    ------
    FileRefusedError
        ``fn`` did not return within ``timeout_s`` (it may still be running on its thread).
    Exception
        Whatever ``fn`` raises.
    """
    loop = asyncio.get_running_loop()
    fut = loop.run_in_executor(_executor(), functools.partial(fn, *args))
    try:
        return await asyncio.wait_for(fut, timeout_s)
    except TimeoutError:
        raise FileRefusedError(
            path, f"was not {doing} within {timeout_s:g} s: the file system does not answer", what
        ) from None
