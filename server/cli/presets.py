"""``pam-control presets``: list, save and delete the controller presets of a running server.

Registered into the ``pam-control`` command through the ``pam_control.commands`` entry-point
group. It talks to the server's REST API (``GET/POST /api/controller/presets``,
``DELETE /api/controller/presets/{name}``) through :func:`pam_control.rest.request`, the
commands' one HTTP call (the standard library), so the presets file keeps one owner, the
server's web process.

The server is ``--url`` (default ``$PAM_URL``, else ``http://127.0.0.1:8000``), the token
``--token`` (default ``$PAM_TOKEN``). A refusal of the server (409, 422, ...) exits with status 1
and its one-line message; an unreachable server likewise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.parse
from typing import Any

from pam_control.cli import ArgError

__all__ = ["register_presets"]

_DEFAULT_URL = "http://127.0.0.1:8000"


def register_presets(sub: Any) -> None:
    """Add the ``presets`` sub-command (``list``, ``save``, ``delete``)."""
    p: argparse.ArgumentParser = sub.add_parser(
        "presets", help="controller presets of a running server: list, save, delete"
    )
    inner = p.add_subparsers(dest="presets_command", metavar="ACTION", parser_class=type(p))
    inner.required = True

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--url", default=None, help=f"server ($PAM_URL, else {_DEFAULT_URL})")
        q.add_argument("--token", default=None, help="API token (default: $PAM_TOKEN)")

    q = inner.add_parser("list", help="built-in and user presets")
    common(q)
    q.add_argument("--json", action="store_true", help="the server's reply as JSON")
    q.set_defaults(func=_cmd_list)

    q = inner.add_parser("save", help="save a user preset")
    q.add_argument("name", metavar="NAME", help="1-40 characters: letters, digits, _ - .")
    src = q.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-current", action="store_true", help="the controller settings in force")
    src.add_argument(
        "--body", metavar="FILE", help="a JSON controller body ('-' for stdin), as PUT takes"
    )
    q.add_argument("--description", default="", help="what it is for (one line)")
    q.add_argument("--overwrite", action="store_true", help="replace a user preset of this name")
    common(q)
    q.set_defaults(func=_cmd_save)

    q = inner.add_parser("delete", help="delete a user preset")
    q.add_argument("name", metavar="NAME")
    common(q)
    q.set_defaults(func=_cmd_delete)


def _request(args: argparse.Namespace, method: str, path: str, body: Any = None) -> Any:
    base = (args.url or os.environ.get("PAM_URL") or _DEFAULT_URL).rstrip("/")
    if not base.startswith(("http://", "https://")):
        raise ArgError(f"argument --url: {base!r} must start with http:// or https://")
    from pam_control.rest import request  # urllib.request (ssl, http.client): with the call

    token = args.token or os.environ.get("PAM_TOKEN")
    status, raw = request(method, base + path, token, body, timeout_s=15.0, server=base)
    if status >= 400:
        text = raw.decode("utf-8", "replace")
        try:
            message = json.loads(text).get("message") or text
        except (ValueError, AttributeError):
            message = text
        raise ValueError(f"the server refused ({status}): {message}")
    return json.loads(raw) if raw else None


def _cmd_list(args: argparse.Namespace) -> int:
    data = _request(args, "GET", "/api/controller/presets")
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    default = data.get("default")
    print(f"{'name':<20} {'kind':<8} {'mode':<6} {'source':<8} description")
    for p in data.get("presets", []):
        body = p.get("body") or {}
        source = "built-in" if p.get("builtin") else "user"
        name = p["name"] + (" *" if p["name"] == default else "")
        desc = p.get("description") or ""
        if p.get("problem"):
            desc = f"(cannot be applied: {p['problem']}) {desc}"
        print(
            f"{name:<20} {body.get('type', '-'):<8} {body.get('mode') or '-':<6} {source:<8} {desc}"
        )
    print(f"* the server's start-up preset; user presets are kept in {data.get('file', '?')}")
    if data.get("problem"):
        print(f"warning: {data['problem']}")
    return 0


def _read_body(name: str) -> Any:
    """The JSON of ``--body``: stdin for ``-``, else a regular file; both bounded as the server
    bounds what it reads (:mod:`pam_control.safeio`: 1 MiB, 32 levels of nesting)."""
    from pam_control.safeio import MAX_BYTES, MAX_DEPTH, FileRefusedError, json_depth, read_json

    if name != "-":
        return read_json(name, what="--body file")[0]
    text = sys.stdin.read(MAX_BYTES + 1)
    if len(text) > MAX_BYTES:
        raise FileRefusedError("-", f"holds more than {MAX_BYTES} characters", "--body stdin")
    deep = FileRefusedError("-", f"nests deeper than {MAX_DEPTH} levels", "--body stdin")
    try:
        value = json.loads(text)
    except RecursionError:
        raise deep from None
    if json_depth(value, MAX_DEPTH) > MAX_DEPTH:
        raise deep
    return value


def _cmd_save(args: argparse.Namespace) -> int:
    body: dict[str, Any] = {"name": args.name, "description": args.description}
    if args.overwrite:
        body["overwrite"] = True
    if args.from_current:
        body["from_current"] = True
    else:
        from pam_control.safeio import FileRefusedError  # asyncio: not when the parser is built

        try:
            ctrl = _read_body(args.body)
        except FileRefusedError as exc:  # a FIFO, a device, too large, too deep
            raise ArgError(f"argument --body: {exc}") from None
        except ValueError as exc:
            raise ArgError(f"argument --body: not JSON ({exc})") from None
        if not isinstance(ctrl, dict):
            raise ArgError("argument --body: must hold a JSON object (a controller body)")
        body["controller"] = ctrl
    saved = _request(args, "POST", "/api/controller/presets", body)
    ctrl = saved.get("body") or {}
    print(f"saved preset {saved['name']!r}: {ctrl.get('type')} {ctrl.get('mode') or ''}".rstrip())
    return 0


def _cmd_delete(args: argparse.Namespace) -> int:
    name = urllib.parse.quote(args.name, safe="")
    _request(args, "DELETE", f"/api/controller/presets/{name}")
    print(f"deleted preset {args.name!r}")
    return 0
