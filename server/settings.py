"""Server settings: pydantic-settings with the ``PAM_`` environment prefix.

Every knob of the live server is here, with its bounds, so a bad value in the environment fails
at start-up with a message naming the variable. The CLI (``pam-control serve``) builds a
:class:`Settings` from the environment and overrides the fields given on the command line.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from pam_control.controllers import PRESETS
from pam_control.plants.registry import PLANTS
from pam_control.serialframe import BAUD_RATES

__all__ = [
    "LEGACY_CONTROLLER_FIELDS",
    "LIVE_PLANTS",
    "Settings",
    "default_web_dir",
    "is_loopback_host",
]

#: The plants the server can drive: the simulated ones of the registry, and the real rig over UDP.
LIVE_PLANTS: tuple[str, ...] = (*PLANTS, "udp", "serial")

#: The settings that choose the paper's law as the initial controller instead of the preset.
LEGACY_CONTROLLER_FIELDS = frozenset({"controller", "mode", "boundary_layer_deg"})


def default_web_dir() -> Path:
    """The dashboard directory: the repo's ``web/`` next to the package, else ``server/web``."""
    import server

    here = Path(server.__file__).resolve().parent
    repo_web = here.parent / "web"
    if repo_web.is_dir():
        return repo_web
    return here / "web"


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Settings of the live server (environment variables ``PAM_<NAME>``).

    Times are in seconds unless the name says otherwise; angles in degrees, masses in kg.
    """

    model_config = SettingsConfigDict(env_prefix="PAM_", extra="ignore", validate_default=True)

    # -- network and security ----------------------------------------------------------------
    host: str = Field(default="127.0.0.1", description="bind address; non-loopback needs a token")
    port: int = Field(default=8000, ge=0, le=65535, description="TCP port (0: any free port)")
    token: str | None = Field(default=None, description="bearer token required on REST and /ws")
    viewer_token: str | None = Field(
        default=None,
        description="read-only token: the stream, status, runs, exports and (viewer_estop) E-STOP",
    )
    viewer_estop: bool = Field(
        default=True, description="a viewer may press E-STOP (anyone who sees the rig may stop it)"
    )
    control_lock: Literal["auto", "on", "off"] = Field(
        default="auto",
        description="one operator session drives at a time (auto: on when a token is set)",
    )
    control_lock_idle_s: float = Field(
        default=300.0,
        gt=0.0,
        le=86400.0,
        description="the lock lapses after this long without a change from its holder (s)",
    )
    tls_cert: Path | None = Field(default=None, description="TLS certificate (PEM) for HTTPS")
    tls_key: Path | None = Field(default=None, description="TLS private key (PEM) for HTTPS")
    allowed_origins: list[str] = Field(
        default_factory=list,
        description="extra browser origins (scheme://host:port) allowed on /ws and writes",
    )
    allowed_hosts: list[str] = Field(
        default_factory=list, description="extra Host names accepted besides loopback and host"
    )

    # -- HTTP limits (server/api/security.py; docs/server.md "Web-side limits") ---------------
    http_max_body_bytes: int = Field(
        default=65536,
        ge=1024,
        le=64 * 1024 * 1024,
        description="request bodies larger than this (bytes) get 413 before they are read",
    )
    http_body_timeout_s: float = Field(
        default=10.0, gt=0.0, le=600.0, description="a request body must arrive within this (s)"
    )
    http_header_timeout_s: float = Field(
        default=10.0,
        gt=0.0,
        le=600.0,
        description="a request head must arrive within this (s) of the connection or its 1st byte",
    )
    http_keep_alive_s: int = Field(
        default=5, ge=1, le=600, description="idle kept-alive connections are closed after this (s)"
    )
    http_max_connections: int = Field(
        default=100,
        ge=2,
        le=100_000,
        description="open connections (HTTP + WebSocket) beyond which requests get a fast 503",
    )
    http_max_header_bytes: int = Field(
        default=16384,
        ge=1024,
        le=1024 * 1024,
        description="a request head larger than this (bytes) gets 400",
    )

    # -- plant and control ---------------------------------------------------------------------
    plant: str = Field(
        default="twin",
        description="which plant to drive: a simulated one (pam_control.plants.PLANTS) or udp",
    )
    rig: str | None = Field(
        default=None,
        description="the rig: HOST:PORT for plant=udp, a device path (/dev/ttyACM0) for "
        "plant=serial",
    )
    baud: int = Field(
        default=1_000_000,
        description="plant=serial: the line rate, bit/s (pam_control.serialframe.BAUD_RATES)",
    )
    profile: str | None = Field(
        default=None,
        description="a rig profile saved by pam-control commission (beside the run database): "
        "its sign setting, design model and controller are the initial ones",
    )
    initial_controller: dict[str, Any] | None = Field(
        default=None,
        description="(from --profile) the initial controller's body, as PUT /api/controller",
    )
    initial_model: dict[str, Any] | None = Field(
        default=None, description="(from --profile) the initial design model {a, b, Ts}"
    )
    invert_theta: bool = Field(
        default=False,
        description="negate the measured angle: the sign fix for a potentiometer wired the "
        "other way (commissioning's polarity stage says when)",
    )
    rig_watchdog_ticks: int = Field(
        default=3, ge=1, le=1000, description="plant=udp: ticks without a fresh measurement allowed"
    )
    seed: int | None = Field(default=0, description="seed of the simulated plant's noise")
    plant_noise_deg: float | None = Field(
        default=None,
        ge=0.0,
        le=10.0,
        description="potentiometer noise of the simulated plant (deg, 1 sigma); None: the "
        "plant's own (pam_control.plants.registry.PLANT_NOISE_DEG, 0.05)",
    )
    theta_limit_deg: float = Field(
        default=60.0,
        gt=0.0,
        le=180.0,
        description="|theta| beyond this trips; bounds reference peaks",
    )
    u_raw_limit_v: float = Field(default=1.0e4, gt=0.0, description="|u_raw| beyond this trips (V)")
    preset: str = Field(
        default="hardware",
        description="initial controller: a built-in preset (" + ", ".join(PRESETS) + ")",
    )
    controller: Literal["asmc", "smc"] = Field(
        default="asmc",
        description="initial law, the paper's (Table II gains), instead of the preset: used only "
        "when this, mode or boundary_layer_deg is given",
    )
    mode: Literal["paper", "safe"] = Field(
        default="safe", description="the paper's law's mode (with controller)"
    )
    boundary_layer_deg: float | None = Field(
        default=0.5, gt=0.0, description="the paper's law's boundary layer (safe mode); None: sign"
    )
    confirm_paper: bool = Field(
        default=False,
        description="allow an initial controller in the paper's mode on a plant that is not "
        "simulated (it winds up under saturation)",
    )
    estop_safe: Literal["hold", "ramp", "vent"] = Field(
        default="hold", description="safe state after an e-stop: hold, ramp (to P0) or vent"
    )
    safe_ramp_s: float = Field(
        default=2.0, gt=0.0, le=60.0, description="duration of a safe-state ramp to P0 (s)"
    )
    start_ramp_s: float = Field(
        default=1.0,
        ge=0.0,
        le=60.0,
        description="a start ramps the reference in from the measured angle over this (s); 0: no",
    )
    reference_blend_s: float = Field(
        default=0.5,
        ge=0.0,
        le=60.0,
        description="a reference changed during a run is blended in over this (s); 0: at once",
    )
    autostart: bool = Field(default=False, description="start a run as soon as the server is up")

    # -- timing --------------------------------------------------------------------------------
    timing: Literal["thread", "asyncio", "manual"] = Field(
        default="thread",
        description="thread: a timing thread sleeping to absolute deadlines (default); "
        "asyncio: an event-loop task; manual: ticks only on service.step() (tests)",
    )
    switch_interval_ms: float | None = Field(
        default=0.5,
        gt=0.0,
        le=100.0,
        description="sys.setswitchinterval while ticking; None: leave",
    )
    gc_freeze: bool = Field(default=True, description="gc.freeze() after start-up")
    rt_priority: int = Field(
        default=0,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the timing thread (needs root or CAP_SYS_NICE); 0: off",
    )
    nice: int | None = Field(
        default=None, ge=-20, le=19, description="nice value of the server process; None: leave"
    )
    timing_window_s: float = Field(
        default=60.0, ge=1.0, le=3600.0, description="window of the lateness/compute percentiles"
    )

    # -- the loop process (server/loop/process.py, server/loop/remote.py; docs/server.md) ------
    loop_process: bool | None = Field(
        default=None,
        description="run the control loop in its own OS process; None: yes with timing=thread",
    )
    loop_clock: Literal["sleep", "spin"] = Field(
        default="sleep",
        description="loop process: sleep to each deadline (clock_nanosleep), or sleep to "
        "loop_spin_us before it and spin",
    )
    loop_spin_us: float = Field(
        default=500.0, ge=0.0, le=4000.0, description="loop_clock=spin: the spun part (us)"
    )
    loop_cpu: int | None = Field(
        default=None, ge=0, le=4095, description="loop process: pin the timing thread to this CPU"
    )
    loop_rt_priority: int | None = Field(
        default=None,
        ge=0,
        le=99,
        description="loop process: SCHED_FIFO priority of the timing thread; None: rt_priority "
        "if given, else 10 where permitted (root or CAP_SYS_NICE); 0: off",
    )
    loop_start_timeout_s: float = Field(
        default=60.0, gt=0.0, le=600.0, description="the loop process must be ready within this"
    )
    loop_command_timeout_s: float = Field(
        default=5.0, gt=0.0, le=600.0, description="a command must be acknowledged within this"
    )
    web_timeout_s: float = Field(
        default=1.0,
        ge=0.0,
        le=60.0,
        description="loop process: the web side's event loop silent this long (hung, stopped) "
        "while running: the safe state for a fault and the run ends; 0: not watched",
    )
    estop_listener: bool = Field(
        default=True,
        description="a dedicated e-stop port outside the web event loop (loop process only)",
    )
    estop_port: int | None = Field(
        default=None,
        ge=0,
        le=65535,
        description="TCP port of the e-stop listener; None: port + 1 (a free port if taken or "
        "when port is 0); 0: a free port",
    )

    foxglove_port: int | None = Field(
        default=None,
        ge=0,
        le=65535,
        description="TCP port of a Foxglove WebSocket server streaming the loop live (the "
        "foxglove extra); None: none; 0: a free port; loopback hosts only",
    )

    # -- streaming and history -------------------------------------------------------------------
    ws_frame_hz: float = Field(
        default=40.0, ge=20.0, le=50.0, description="samples frames per second"
    )
    ws_queue_s: float = Field(
        default=2.0, gt=0.0, le=60.0, description="per-client backlog (s of ticks) before dropping"
    )
    history_s: float = Field(
        default=60.0, ge=1.0, le=600.0, description="sample history for /api/samples"
    )

    # -- files ---------------------------------------------------------------------------------
    db: Path | None = Field(default=None, description="run database path (run storage)")
    record: bool = Field(default=True, description="record every run (run storage)")
    archive: str | None = Field(
        default=None,
        description="lab archive: a folder or an fsspec URL (s3://bucket/prefix) for ended runs",
    )
    archive_options: dict[str, Any] = Field(
        default_factory=dict,
        description="the archive URL's fsspec options (s3fs: endpoint_url, key, secret, anon, "
        "client_kwargs); PAM_ARCHIVE_OPTIONS as a JSON object",
    )
    rig_name: str | None = Field(default=None, description="this rig's name in the archive")
    retention_max_mb: float | None = Field(
        default=2048.0, gt=0.0, description="run database size limit (MB); None: unlimited"
    )
    retention_days: float | None = Field(
        default=None, gt=0.0, description="drop runs older than this"
    )
    web_dir: Path = Field(default_factory=default_web_dir, description="dashboard files")
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    @field_validator("archive", mode="before")
    @classmethod
    def _empty_archive_is_none(cls, v: object) -> object:
        # a Path given in code is kept as its text (a URL is never made a Path: s3:// -> s3:/)
        if isinstance(v, os.PathLike):
            return os.fspath(v)
        return None if isinstance(v, str) and v.strip() == "" else v

    @field_validator("db", mode="before")
    @classmethod
    def _empty_db_is_default(cls, v: object) -> object:
        # PAM_DB= (empty) means "the default path", as the runs CLI reads it, not the cwd ".".
        return None if isinstance(v, str) and v.strip() == "" else v

    @field_validator("plant")
    @classmethod
    def _check_plant(cls, v: str) -> str:
        if v not in LIVE_PLANTS:
            raise ValueError(
                f"plant must be one of {', '.join(map(repr, LIVE_PLANTS))} (got {v!r})"
            )
        return v

    @field_validator("preset")
    @classmethod
    def _check_preset(cls, v: str) -> str:
        if v not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(map(repr, PRESETS))} (got {v!r})")
        return v

    @model_validator(mode="after")
    def _noise_of_a_simulated_plant(self) -> Settings:
        if self.plant in ("udp", "serial") and self.plant_noise_deg is not None:
            raise ValueError(
                "plant_noise_deg is a simulated plant's noise; a real rig "
                f"(plant {self.plant}) has its own"
            )
        return self

    @model_validator(mode="after")
    def _rig_matches_plant(self) -> Settings:
        rig = self.rig
        if rig is None:
            return self
        if self.plant == "serial" and not rig.startswith("/"):
            raise ValueError(
                f"rig must be a device path such as /dev/ttyACM0 with plant serial (got {rig!r})"
            )
        if self.plant == "udp" and rig.startswith("/"):
            raise ValueError(f"rig must be HOST:PORT with plant udp (got {rig!r})")
        return self

    @model_validator(mode="after")
    def _foxglove_on_loopback(self) -> Settings:
        if self.foxglove_port is not None and not is_loopback_host(self.host):
            raise ValueError(
                f"foxglove_port on host {self.host!r}: the Foxglove protocol has no "
                "authentication, so it serves loopback only (tunnel it, e.g. ssh -L)"
            )
        return self

    @model_validator(mode="after")
    def _preset_or_paper_law(self) -> Settings:
        legacy = sorted(LEGACY_CONTROLLER_FIELDS & self.model_fields_set)
        if legacy and "preset" in self.model_fields_set:
            raise ValueError(
                f"preset and {', '.join(legacy)} both given: the initial controller is either a "
                "preset or the paper's law (controller, mode, boundary_layer_deg), not both"
            )
        return self

    @property
    def legacy_controller(self) -> bool:
        """True when the initial law is the paper's (``controller``/``mode``/``boundary_layer_deg``
        given), not the preset."""
        return bool(LEGACY_CONTROLLER_FIELDS & self.model_fields_set)

    @field_validator("baud")
    @classmethod
    def _check_baud(cls, v: int) -> int:
        if v not in BAUD_RATES:
            raise ValueError(f"baud must be one of {', '.join(map(str, BAUD_RATES))} (got {v!r})")
        return v

    @field_validator("rig")
    @classmethod
    def _check_rig(cls, v: str | None) -> str | None:
        if v is None or v == "":
            return None
        if v.startswith("/"):  # a serial device (plant serial)
            if "\x00" in v or len(v) > 4096:
                raise ValueError("rig: a device path must be a plain path")
            return v
        host, sep, port = v.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(
                f"rig must be HOST:PORT with PORT in 1..65535, or a serial device path (got {v!r})"
            )
        return v

    @field_validator("token", "viewer_token")
    @classmethod
    def _check_token(cls, v: str | None, info: ValidationInfo) -> str | None:
        if v is None or v == "":
            return None
        if len(v) < 8 or any(c.isspace() for c in v):
            raise ValueError(f"{info.field_name} must be at least 8 characters without whitespace")
        return v

    @model_validator(mode="after")
    def _check_roles_and_tls(self) -> Settings:
        if self.viewer_token is not None:
            if self.token is None:
                raise ValueError(
                    "viewer_token needs an operator token: give --token T as well (without one "
                    "everybody is an operator)"
                )
            if self.viewer_token == self.token:
                raise ValueError("viewer_token must differ from the operator's token")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: give both --tls-cert and --tls-key")
        return self

    @property
    def lock_enabled(self) -> bool:
        """True when the control lock is on (``auto``: when a token is set)."""
        return self.control_lock == "on" or (self.control_lock == "auto" and bool(self.token))

    @property
    def tls(self) -> bool:
        """True when the server speaks HTTPS (a certificate and a key are given)."""
        return self.tls_cert is not None and self.tls_key is not None

    @property
    def loopback(self) -> bool:
        """True when the bind address is a loopback address."""
        return is_loopback_host(self.host)
