"""``pam-control serve``: the live server (registered through the ``pam_control.commands`` group).

Builds :class:`server.settings.Settings` from the ``PAM_`` environment, overrides what the command
line gives, refuses a non-loopback bind without a token, makes the plant first (so a bad
``--plant`` / ``--rig`` is a one-line error, not a traceback from inside uvicorn), refuses an
initial controller in the paper's mode on a real rig without ``--confirm-paper``, prints the URL
and runs uvicorn with one worker (the hub lives in it; the loop in its own process unless
``PAM_LOOP_PROCESS=0`` or ``--timing asyncio``: docs/server.md).
"""

from __future__ import annotations

import argparse
from typing import Any

from pam_control.cli import ArgError, bounded_float, bounded_int
from pam_control.names import PLANTS, PRESET_NAMES, SAFE_MODES

from .runs import add_archive_option

__all__ = ["register_serve"]


def register_serve(sub: Any) -> None:
    """Add the ``serve`` sub-command to the ``pam-control`` parser."""
    p: argparse.ArgumentParser = sub.add_parser(
        "serve", help="the live control server and dashboard (REST, WebSocket)"
    )
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    p.add_argument("--plant", choices=(*PLANTS, "udp", "serial"), default=None, help="default twin")
    p.add_argument(
        "--rig",
        default=None,
        help="the rig: HOST:PORT with --plant udp, a device (/dev/ttyACM0) with --plant serial",
    )
    p.add_argument(
        "--baud",
        type=int,
        default=None,
        help="line rate of --plant serial, bit/s (default 1000000; or PAM_BAUD)",
    )
    p.add_argument(
        "--plant-noise-deg",
        type=bounded_float(0.0, 10.0),
        default=None,
        help="potentiometer noise of the simulated plant, deg (1 sigma) [0, 10] (default: the "
        "plant's own, 0.05; or PAM_PLANT_NOISE_DEG)",
    )
    p.add_argument(
        "--profile",
        default=None,
        help="start from a rig profile saved by pam-control commission (its sign setting, "
        "model and controller; or PAM_PROFILE)",
    )
    p.add_argument(
        "--invert-theta",
        action="store_true",
        default=None,
        help="negate the measured angle: the sign fix for a potentiometer wired the other way "
        "(or PAM_INVERT_THETA; see pam-control commission)",
    )
    p.add_argument("--token", default=None, help="the operator's bearer token (or PAM_TOKEN)")
    p.add_argument(
        "--viewer-token",
        default=None,
        help="a read-only token: stream, status, runs, exports and E-STOP (or PAM_VIEWER_TOKEN)",
    )
    p.add_argument(
        "--no-viewer-estop",
        dest="viewer_estop",
        action="store_false",
        default=None,
        help="viewers may not press E-STOP (default: they may; or PAM_VIEWER_ESTOP=false)",
    )
    p.add_argument(
        "--control-lock",
        choices=("auto", "on", "off"),
        default=None,
        help="one operator session drives at a time (auto: on when a token is set)",
    )
    p.add_argument("--tls-cert", default=None, help="TLS certificate, PEM (HTTPS; or PAM_TLS_CERT)")
    p.add_argument("--tls-key", default=None, help="TLS private key, PEM (or PAM_TLS_KEY)")
    p.add_argument("--db", default=None, help="run database path (or PAM_DB)")
    p.add_argument(
        "--no-record",
        dest="record",
        action="store_false",
        default=None,
        help="do not record runs (or PAM_RECORD=false)",
    )
    p.add_argument(
        "--archive",
        default=None,
        metavar="DIR|URL",
        help="lab archive: a folder or a URL (s3://BUCKET/PREFIX; or PAM_ARCHIVE)",
    )
    add_archive_option(p)
    p.add_argument("--rig-name", default=None, help="rig name in the archive (default: host)")
    p.add_argument(
        "--timing", choices=("thread", "asyncio"), default=None, help="loop timing (thread)"
    )
    p.add_argument("--autostart", action="store_true", default=None, help="start a run at once")
    p.add_argument(
        "--foxglove-port",
        type=bounded_int(0, 65535),
        default=None,
        help="also stream live on the Foxglove WebSocket protocol on this port [0, 65535] "
        "(0: a free port; loopback only; needs the foxglove extra; or PAM_FOXGLOVE_PORT)",
    )
    p.add_argument(
        "--preset",
        choices=PRESET_NAMES,
        default=None,
        help="initial controller preset (default hardware; or PAM_PRESET)",
    )
    p.add_argument(
        "--estop-safe",
        dest="estop_safe",
        choices=SAFE_MODES,
        default=None,
        help="safe state after an e-stop: hold (default), ramp to P0, vent",
    )
    p.add_argument(
        "--confirm-paper",
        dest="confirm_paper",
        action="store_true",
        default=None,
        help="allow an initial controller in the paper's mode on a real rig (udp, serial)",
    )
    p.add_argument(
        "--log-level",
        choices=("critical", "error", "warning", "info", "debug"),
        default=None,
        help="uvicorn log level (info)",
    )
    p.add_argument("--access-log", action="store_true", help="log every HTTP request")
    p.set_defaults(func=_serve)


def _settings(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from server.settings import Settings

    overrides = {
        name: getattr(args, name)
        for name in (
            "host",
            "port",
            "plant",
            "rig",
            "baud",
            "plant_noise_deg",
            "profile",
            "invert_theta",
            "token",
            "viewer_token",
            "viewer_estop",
            "control_lock",
            "tls_cert",
            "tls_key",
            "db",
            "record",
            "archive",
            "rig_name",
            "timing",
            "autostart",
            "foxglove_port",
            "preset",
            "estop_safe",
            "confirm_paper",
        )
        if getattr(args, name, None) is not None
    }
    if getattr(args, "log_level", None) is not None:
        overrides["log_level"] = args.log_level
    if getattr(args, "archive_options", None):
        overrides["archive_options"] = dict(args.archive_options)
    try:
        settings = Settings(**overrides)
        if settings.profile:
            overrides.update(_from_profile(settings))
            settings = Settings(**overrides)
        return settings
    except SettingsError as exc:  # a PAM_ variable that does not parse (a dict's JSON)
        import re

        m = re.search(r'field "(\w+)"', str(exc))
        name = f"PAM_{m[1].upper()}" if m else "a PAM_ variable"
        raise ArgError(f"{name}: cannot be parsed (a JSON value is expected)") from None
    except ValidationError as exc:
        err = exc.errors()[0]
        name = str(err["loc"][0]) if err.get("loc") else "setting"
        if not err.get("loc"):  # a check across settings: its message names them
            raise ArgError(str(err["msg"]).removeprefix("Value error, ")) from None
        flag = "--" + name.replace("_", "-") if name in overrides else "PAM_" + name.upper()
        raise ArgError(f"{flag}: {err['msg']}") from None


def _from_profile(settings: Any) -> dict[str, Any]:
    """The settings a rig profile gives (``--profile NAME``), or ArgError naming the profile."""
    from pam_control.runs.data import resolve_db_path
    from server.rig.profiles import ProfileError, load_profile, profiles_path

    path = profiles_path(resolve_db_path(None if settings.db is None else str(settings.db)))
    try:
        prof = load_profile(path, settings.profile)
    except ProfileError as exc:
        raise ArgError(f"--profile {settings.profile}: {exc}") from None
    return {
        "profile": prof.name,
        "invert_theta": prof.invert_theta or settings.invert_theta,
        "initial_controller": prof.controller,
        "initial_model": {k: prof.model[k] for k in ("a", "b", "Ts")},
    }


def _check_archive(settings: Any, timeout_s: float = 10.0) -> None:
    """A bad ``--archive`` (or rig name) refuses the start; an unreachable one is a warning.

    The archive is looked at once, for at most ``timeout_s``: a store that does not answer now
    does not keep the rig from running (the archiver tries again, and nothing recorded is lost).
    """
    import threading

    from pam_control.runs.archive import ArchiveError, check_rig, open_archive

    try:
        fs, root = open_archive(settings.archive, settings.archive_options)
    except ArchiveError as exc:
        raise ArgError(f"--archive: {exc}") from None
    if settings.rig_name is not None:
        try:
            check_rig(settings.rig_name)
        except ValueError as exc:
            raise ArgError(f"--rig-name: {exc}") from None
    failure: list[str] = []
    refused: list[str] = []

    protocols = fs.protocol if isinstance(fs.protocol, tuple | list) else (fs.protocol,)
    bucket = root.split("/", 1)[0] if set(protocols) & {"s3", "s3a", "gs", "gcs"} else ""

    def look() -> None:
        try:
            fs.invalidate_cache(root)
            if bucket and not fs.exists(bucket):
                failure.append(f"bucket {bucket} does not exist; the archiver does not create it")
                return
            fs.exists(f"{root}/runs")
        except TypeError as exc:  # an option the file system does not take
            refused.append(str(exc))
        except Exception as exc:
            failure.append(f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}")

    t = threading.Thread(target=look, name="pam-archive-check", daemon=True)
    t.start()
    t.join(timeout_s)
    if refused:
        raise ArgError(f"--archive-option: {refused[0]} (the options of {settings.archive})")
    if t.is_alive():
        failure.append(f"no answer in {timeout_s:g} s")
    if failure:
        print(
            f"pam-control: WARNING: --archive {settings.archive}: cannot reach it now "
            f"({failure[0]}); every ended run is archived once it answers"
        )


def _serve(args: argparse.Namespace) -> int:
    import inspect

    import uvicorn

    from pam_control.runs.data import resolve_db_path
    from pam_control.runs.schema import check_writable
    from server.api.app import PaperStartError, check_initial_controller, create_app
    from server.api.security import guarded_http_protocol, redacting_log_config
    from server.api.tls import check_tls, insecure_warning
    from server.loop.remote import loop_process_enabled
    from server.rig.plants import PlantError, make_live_plant

    settings = _settings(args)
    if not settings.loopback and not settings.token:
        raise ArgError(
            f"--host {settings.host} is not a loopback address: refusing to let the network drive "
            "the rig without a token (give --token T or PAM_TOKEN, or bind 127.0.0.1)"
        )
    if settings.port == 0:
        raise ArgError("--port must be in 1..65535 (0 would hide the URL)")
    fingerprint = check_tls(settings)
    if settings.foxglove_port is not None:
        import importlib.util

        if importlib.util.find_spec("foxglove") is None:
            raise ArgError(
                "--foxglove-port needs the foxglove-sdk package: pip install "
                "'pam-control[foxglove]'"
            )
    if settings.record:
        # A database from a newer pam-control is refused here, in one line, not by a traceback
        # from the lifespan (the run store refuses it too, and never overwrites it).
        check_writable(resolve_db_path(None if settings.db is None else str(settings.db)))
    if settings.archive is not None:
        _check_archive(settings)
    try:
        plant = make_live_plant(settings)
    except PlantError as exc:
        raise ArgError(str(exc)) from None
    try:
        check_initial_controller(settings, plant)
    except PaperStartError as exc:
        plant.close()
        raise ArgError(f"refusing to start: {exc}") from None
    if loop_process_enabled(settings):
        # The loop process builds its own plant from the settings: this one only checked them.
        if not inspect.iscoroutinefunction(plant.close):
            plant.close()
        app = create_app(settings)
    else:
        app = create_app(settings, plant=plant)
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    url = f"{'https' if settings.tls else 'http'}://{host}:{settings.port}/"
    mode = "SIMULATED" if plant.simulated else "REAL RIG"
    print(f"pam-control: serving {url} (plant {plant.name}, {mode}); API docs at {url}docs")
    if settings.token:
        print(f"pam-control: open {url}?token={settings.token} in a browser")
    if fingerprint:
        print(f"pam-control: TLS certificate SHA-256 fingerprint {fingerprint}")
    elif settings.token and not settings.loopback:
        print(f"pam-control: WARNING: {insecure_warning(settings)}")
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        workers=1,
        log_level=settings.log_level,
        log_config=redacting_log_config(),
        access_log=bool(args.access_log),
        ws_max_size=65536,
        timeout_graceful_shutdown=3,
        # Limits (server/api/security.py): a request head must arrive in time, open connections are
        # capped (a fast 503 beyond), idle kept-alive ones are closed, heads are bounded.
        http=guarded_http_protocol(settings.http_header_timeout_s, settings.http_max_connections),
        timeout_keep_alive=settings.http_keep_alive_s,
        h11_max_incomplete_event_size=settings.http_max_header_bytes,
        ssl_certfile=str(settings.tls_cert) if settings.tls else None,
        ssl_keyfile=str(settings.tls_key) if settings.tls else None,
    )
    return 0
