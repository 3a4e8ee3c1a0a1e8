"""Load and validate the vehicle configuration into frozen dataclasses.

The defaults live in `firmware/config.toml`; an optional overlay file replaces single keys. Every
error is a `ConfigError` whose message names the file and the key, so a user sees one line, never a
traceback, and nothing runs on a half-valid configuration.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_PATH = Path(__file__).with_name("config.toml")


class ConfigError(Exception):
    """A configuration file is unreadable or holds a bad value; the message names file and key."""


# ---- field rules ---------------------------------------------------------------------------------

def rng(lo: float | None = None, hi: float | None = None, **extra: Any) -> Any:
    """A field whose value (or each element) must lie in [lo, hi]."""
    return field(metadata={"lo": lo, "hi": hi, **extra})


def choice(*options: str) -> Any:
    return field(metadata={"choices": options})


def ordered(lo: float | None = None, hi: float | None = None) -> Any:
    """A [min, max] pair with min <= max."""
    return field(metadata={"lo": lo, "hi": hi, "ordered": True, "length": 2})


# ---- sections ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CameraConfig:
    backend: str = choice("v4l2", "picamera2", "replay", "sim")
    device: str = field()
    width: int = rng(16, 4096)
    height: int = rng(16, 4096)
    fps: int = rng(1, 240)
    pixel_format: str = field(metadata={"length_str": 4})
    mount_height_m: float = rng(0.01, 2.0)
    mount_pitch_deg: float = rng(0.0, 90.0)
    hfov_deg: float = rng(10.0, 170.0)
    mount_forward_m: float = rng(-1.0, 2.0)
    replay_path: str = field()
    replay_fps: float = rng(0.0, 1000.0)
    replay_loop: bool = field()
    open_timeout_s: float = rng(0.0, 60.0)
    frame_timeout_ms: int = rng(10, 10000)
    lores_scale: int = rng(1, 8)
    lock_after_s: float = rng(0.0, 60.0)


@dataclass(frozen=True)
class ColorProfile:
    """HSV range on OpenCV's scales; h[0] > h[1] means the hue range wraps round 0."""
    h: tuple[int, int] = rng(0, 179, length=2)
    s: tuple[int, int] = ordered(0, 255)
    v: tuple[int, int] = ordered(0, 255)

    @property
    def wraps(self) -> bool:
        return self.h[0] > self.h[1]


@dataclass(frozen=True)
class VisionConfig:
    mode: str = choice("fast", "paper")
    blur_ksize: int = rng(1, 31, odd=True)
    blur_sigma: float = rng(0.0, 20.0)
    min_area_px: int = rng(0, 10_000_000)
    roi: tuple[int, int, int, int] = rng(0, 4096, length=4)
    track: str = field()
    detect: tuple[str, ...] = field()
    bands: int = rng(1, 64)
    fast_step: int = rng(1, 16)
    colors: dict[str, ColorProfile] = field(metadata={"table_of": ColorProfile})


@dataclass(frozen=True)
class SteeringConfig:
    # [min, max]: a reversed pair would silently mirror the steering, so it is refused
    input_range_deg: tuple[float, float] = rng(-180.0, 180.0, length=2, distinct=True, ordered=True)
    output_range_deg: tuple[float, float] = rng(-90.0, 90.0, length=2, distinct=True, ordered=True)


@dataclass(frozen=True)
class DriveConfig:
    type: str = choice("differential", "ackermann")
    wheel_base_m: float = rng(0.02, 2.0)
    track_m: float = rng(0.02, 2.0)
    ticks_per_m: int = rng(10, 1_000_000)
    max_speed_m_s: float = rng(0.05, 10.0)
    accel_m_s2: float = rng(0.1, 20.0)
    decel_m_s2: float = rng(0.1, 20.0)
    failsafe_decel_m_s2: float = rng(0.1, 20.0)
    command_timeout_ms: int = rng(50, 1000)
    wheel_kp: float = rng(0.0, 100.0)
    wheel_ki: float = rng(0.0, 1000.0)
    deadband: float = rng(0.0, 0.5)
    servo_min_us: int = rng(500, 2500)
    servo_max_us: int = rng(500, 2500)
    servo_trim_us: int = rng(-500, 500)
    max_steer_deg: float = rng(1.0, 60.0)
    telemetry_hz: int = rng(1, 200)


@dataclass(frozen=True)
class LinkConfig:
    kind: str = choice("serial", "can")
    port: str = field()
    baud: int = rng(1200, 4_000_000)
    interface: str = field()
    channel: str = field()
    bitrate: int = rng(10_000, 1_000_000)
    node_id: int = rng(1, 15)
    hello_timeout_s: float = rng(0.05, 60.0)
    reconnect_min_s: float = rng(0.01, 60.0)
    reconnect_max_s: float = rng(0.01, 600.0)
    link_timeout_ms: int = rng(20, 10000)


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = rng(0.0, 2000.0)
    pacing: str = choice("timer", "camera")
    clock: str = choice("monotonic", "sim")
    controller: str = choice("ains", "grip", "paper", "regions", "donkey")
    speed_m_s: float = rng(0.0, 10.0)
    auto_arm: bool = field()
    arm_gpio: int = rng(-1, 1023)
    arm_gpio_active_low: bool = field()
    line_lost_timeout_s: float = rng(0.0, 60.0)
    line_lost_speed_factor: float = rng(0.0, 1.0)
    reacquire_frames: int = rng(1, 1000)
    status_period_s: float = rng(0.1, 3600.0)
    spin_us: int = rng(0, 10000)


@dataclass(frozen=True)
class RealtimeConfig:
    sched_priority: int = rng(0, 99)
    cpu_affinity: tuple[int, ...] = rng(0, 1023)
    mlockall: bool = field()


@dataclass(frozen=True)
class GcsConfig:
    enabled: bool = field()
    url: str = field()
    baud: int = rng(1200, 4_000_000)
    system_id: int = rng(1, 255)
    component_id: int = rng(1, 255)
    telemetry_hz: float = rng(0.1, 50.0)
    required: bool = field()
    timeout_s: float = rng(0.2, 60.0)
    failsafe_action: str = choice("hold", "stop")
    manual_timeout_s: float = rng(0.05, 10.0)
    manual_speed_m_s: float = rng(0.0, 10.0)
    manual_curvature_1pm: float = rng(0.0, 20.0)
    key_file: str = field()
    param_file: str = field()


@dataclass(frozen=True)
class ControlConfig:
    lookahead_m: float = rng(0.05, 5.0)
    lookahead_per_m_s: float = rng(0.0, 2.0)
    lookahead_per_m2_s2: float = rng(0.0, 2.0)
    lat_acc_m_s2: float = rng(0.1, 20.0)
    latency_s: float = rng(0.0, 1.0)
    speed_rise_m_s2: float = rng(0.01, 50.0)
    grip_m_s2: float = rng(0.1, 50.0)
    grip_frac: float = rng(0.05, 1.0)
    grip_decel_frac: float = rng(0.05, 1.0)
    grip_accel_frac: float = rng(0.05, 1.0)
    grip_unseen_radius_m: float = rng(0.05, 100.0)
    grip_delay_s: float = rng(0.0, 1.0)
    regions_angle_deg: float = rng(0.1, 60.0)
    regions_centre_frac: float = rng(0.01, 0.99)
    donkey_band: tuple[float, float] = ordered(0.0, 1.0)
    donkey_kp: float = rng(0.0, 1000.0)
    donkey_ki: float = rng(0.0, 1000.0)
    donkey_kd: float = rng(0.0, 1000.0)


@dataclass(frozen=True)
class MissionConfig:
    file: str = field()
    marker_color: str = field()
    marker_min_across_m: float = rng(0.01, 2.0)
    marker_max_length_m: float = rng(0.01, 2.0)
    fork_within_m: float = rng(0.1, 1000.0)
    marker_within_m: float = rng(0.1, 1000.0)
    dwell_s: float = rng(0.0, 3600.0)
    brake_m_s2: float = rng(0.1, 20.0)
    stop_lag_s: float = rng(0.0, 1.0)
    odometry_lag_s: float = rng(0.0, 1.0)
    creep_m_s: float = rng(0.0, 1.0)
    stop_tolerance_m: float = rng(0.0, 0.5)
    fork_pass_m: float = rng(0.05, 10.0)


@dataclass(frozen=True)
class ConsoleConfig:
    enabled: bool = field()
    bind: str = field()
    port: int = rng(1, 65535)
    password: str = field()
    session_s: float = rng(1.0, 30 * 86400.0)
    frame_hz: float = rng(0.5, 30.0)
    telemetry_hz: float = rng(1.0, 50.0)
    jpeg_quality: int = rng(10, 100)
    view_width: int = rng(80, 1920)
    bad_logins: int = rng(1, 100)
    lockout_s: float = rng(1.0, 3600.0)
    view_without_login: bool = field()
    param_file: str = field()


@dataclass(frozen=True)
class RecordConfig:
    enabled: bool = field()
    directory: str = field()
    file: str = field()
    max_total_mb: float = rng(1.0, 10_000_000.0)
    min_free_mb: float = rng(0.0, 10_000_000.0)
    frame_fps: float = rng(0.0, 1000.0)
    frame_format: str = choice("jpeg", "png")
    jpeg_quality: int = rng(10, 100)
    event_window_s: float = rng(0.0, 10.0)
    queue_messages: int = rng(8, 100_000)
    chunk_kib: int = rng(16, 65536)


@dataclass(frozen=True)
class Config:
    camera: CameraConfig
    vision: VisionConfig
    steering: SteeringConfig
    drive: DriveConfig
    link: LinkConfig
    loop: LoopConfig
    realtime: RealtimeConfig
    gcs: GcsConfig
    control: ControlConfig
    mission: MissionConfig
    console: ConsoleConfig
    record: RecordConfig
    sources: tuple[str, ...] = ()   # the files this was loaded from, defaults first

    @property
    def control_rate_hz(self) -> float:
        """The control task rate: `[loop] rate_hz`, or the camera fps when that is 0."""
        return self.loop.rate_hz or float(self.camera.fps)


SECTIONS: dict[str, type] = {name: typ for name, typ in typing.get_type_hints(Config).items()
                             if name != "sources"}


# ---- loading -------------------------------------------------------------------------------------

def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None


def _merge(base: dict, over: dict, origin: dict, path: str, prefix: str = "") -> None:
    """Lay `over` onto `base` in place, recording in `origin` which file set each leaf."""
    for key, value in over.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value, origin, path, dotted + ".")
        else:
            base[key] = value
            origin[dotted] = path


def _types_of(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _where(origin: dict, dotted: str, fallback: str) -> str:
    """The file that set a key (or the nearest enclosing table)."""
    probe = dotted
    while probe:
        if probe in origin:
            return origin[probe]
        probe = probe.rpartition(".")[0]
    return fallback


def _label(dotted: str) -> str:
    section, _, key = dotted.rpartition(".")
    return f"[{section}] {key}" if section else f"[{key}]"


def _check_scalar(value: Any, typ: Any, meta: dict, fail) -> Any:
    if typ is bool:
        if not isinstance(value, bool):
            fail(f"expected true or false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail(f"expected an integer, got {value!r}")
    elif typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail(f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):  # TOML allows nan and inf; no setting means either
            fail(f"expected a finite number, got {value!r}")
    elif typ is str:
        if not isinstance(value, str):
            fail(f"expected a string, got {value!r}")
        if "choices" in meta and value not in meta["choices"]:
            fail(f"expected one of {', '.join(meta['choices'])}, got {value!r}")
        if "length_str" in meta and len(value) != meta["length_str"]:
            fail(f"expected {meta['length_str']} characters, got {value!r}")
        return value
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and value < lo or hi is not None and value > hi:
        fail(f"{value!r} is out of range {lo}..{hi}")
    if meta.get("odd") and value % 2 == 0:
        fail(f"expected an odd number, got {value!r}")
    return value


def _build(cls: type, table: Any, dotted: str, origin: dict, default_path: str) -> Any:
    """Check one table against a dataclass and build it; raise ConfigError naming file and key."""
    if not isinstance(table, dict):
        raise ConfigError(f"{_where(origin, dotted, default_path)}: {_label(dotted)}: expected a table")
    hints = _types_of(cls)
    for key in table:
        if key not in hints:
            raise ConfigError(f"{_where(origin, dotted + '.' + key, default_path)}: "
                              f"[{dotted}] {key}: unknown key")
    values = {}
    for f in dataclasses.fields(cls):
        if f.name == "sources":
            continue
        key = f"{dotted}.{f.name}"
        file = _where(origin, key, default_path)

        def fail(msg: str, key: str = key, file: str = file) -> typing.NoReturn:
            raise ConfigError(f"{file}: {_label(key)}: {msg}")

        if f.name not in table:
            fail("missing")
        values[f.name] = _value(hints[f.name], dict(f.metadata), table[f.name], key, origin,
                                default_path, fail)
    return cls(**values)


def _value(typ: Any, meta: dict, raw: Any, dotted: str, origin: dict, default_path: str, fail) -> Any:
    if "table_of" in meta:
        if not isinstance(raw, dict) or not raw:
            fail("expected a table of named entries")
        return {name: _build(meta["table_of"], sub, f"{dotted}.{name}", origin, default_path)
                for name, sub in raw.items()}
    origin_t = typing.get_origin(typ)
    if origin_t is tuple:
        args = typing.get_args(typ)
        elem = args[0]
        if not isinstance(raw, list):
            fail(f"expected a list, got {raw!r}")
        want = meta.get("length", None if (len(args) == 2 and args[1] is Ellipsis) else len(args))
        if want is not None and len(raw) != want:
            fail(f"expected {want} values, got {len(raw)}")
        items = tuple(_check_scalar(v, elem, meta, fail) for v in raw)
        if meta.get("ordered") and items[0] > items[1]:
            fail(f"min {items[0]!r} > max {items[1]!r}")
        if meta.get("distinct") and items[0] == items[1]:
            fail(f"the two ends are equal ({items[0]!r})")
        return items
    if isinstance(typ, types.UnionType):
        typ = typing.get_args(typ)[0]
    return _check_scalar(raw, typ, meta, fail)


def _cross_checks(cfg: Config, origin: dict, default_path: str) -> None:
    def fail(dotted: str, msg: str) -> typing.NoReturn:
        raise ConfigError(f"{_where(origin, dotted, default_path)}: {_label(dotted)}: {msg}")

    v, cam = cfg.vision, cfg.camera
    if v.track not in v.colors:
        fail("vision.track", f"no colour profile named {v.track!r} (have {', '.join(sorted(v.colors))})")
    for name in v.detect:
        if name not in v.colors:
            fail("vision.detect", f"no colour profile named {name!r}")
    if cam.backend == "picamera2":
        s = cam.lores_scale
        if s not in (1, 2, 4, 8) or v.fast_step % s or cam.width % (2 * s) or cam.height % (2 * s):
            fail("camera.lores_scale", f"{s} must be 1, 2, 4 or 8, divide [vision] fast_step = "
                                       f"{v.fast_step} and leave an even lores size")
    x, y, w, h = v.roi
    if w <= 0 or h <= 0 or x + w > cam.width or y + h > cam.height:
        fail("vision.roi", f"{list(v.roi)} does not fit a {cam.width}x{cam.height} frame")
    if cfg.mission.marker_color not in v.colors:
        fail("mission.marker_color", f"no colour profile named {cfg.mission.marker_color!r}")
    if cfg.console.enabled and not cfg.console.password:
        fail("console.enabled", "true, but no [console] password is set (set one, or "
                                "enabled = false)")
    d = cfg.drive
    if d.servo_min_us >= d.servo_max_us:
        fail("drive.servo_min_us", f"min {d.servo_min_us} >= max {d.servo_max_us}")
    if cfg.link.reconnect_min_s > cfg.link.reconnect_max_s:
        fail("link.reconnect_min_s", f"min {cfg.link.reconnect_min_s} > max {cfg.link.reconnect_max_s}")
    # Timing that cannot work: setpoints slower than half the MCU's command timeout trip its
    # watchdog on every gap; telemetry slower than half the link timeout makes the link flap.
    period_ms = 1000.0 / cfg.control_rate_hz
    if period_ms > d.command_timeout_ms / 2:
        key = "loop.rate_hz" if cfg.loop.rate_hz else "camera.fps"
        if "drive.command_timeout_ms" in origin and key not in origin:
            key = "drive.command_timeout_ms"
        fail(key, f"a {period_ms:.0f} ms control period is more than half of "
                  f"[drive] command_timeout_ms = {d.command_timeout_ms}")
    telemetry_ms = 1000.0 / d.telemetry_hz
    if cfg.link.link_timeout_ms < 2 * telemetry_ms:
        key = "drive.telemetry_hz" if "drive.telemetry_hz" in origin else "link.link_timeout_ms"
        fail(key, f"[link] link_timeout_ms = {cfg.link.link_timeout_ms} is less than two telemetry "
                  f"periods ([drive] telemetry_hz = {d.telemetry_hz})")


def load_config(path: str | Path | None = None, overlay: str | Path | None = None,
                *more: str | Path) -> Config:
    """Load the configuration: `path` (default: firmware/config.toml), then `overlay` laid over it
    (then any further overlays in `more`, in order: the replay lays its own over a recording's).

    When `path` is not the defaults file it is itself laid over the defaults, so a user's file need
    only hold the keys it changes.
    """
    default_path = str(DEFAULT_PATH)
    data = _read_toml(DEFAULT_PATH)
    origin: dict[str, str] = {}
    sources = [default_path]
    for extra in (path, overlay, *more):
        if extra is None or Path(extra).resolve() == DEFAULT_PATH.resolve():
            continue
        over = _read_toml(Path(extra))
        _check_known(over, data, str(extra))
        _merge(data, over, origin, str(extra))
        sources.append(str(extra))
    for name in data:
        if name not in SECTIONS:
            raise ConfigError(f"{_where(origin, name, default_path)}: [{name}]: unknown section")
    sections = {name: _build(cls, data.get(name, {}), name, origin, default_path)
                for name, cls in SECTIONS.items()}
    cfg = Config(**sections, sources=tuple(sources))
    _cross_checks(cfg, origin, default_path)
    return cfg


def _check_known(over: dict, base: dict, path: str, prefix: str = "") -> None:
    """Reject keys an overlay invents, except new colour profiles (which are validated in full)."""
    for key, value in over.items():
        dotted = f"{prefix}{key}"
        if prefix == "vision.colors.":
            continue
        if key not in base:
            if not prefix:
                raise ConfigError(f"{path}: [{key}]: unknown section")
            raise ConfigError(f"{path}: {_label(dotted)}: unknown key")
        if isinstance(value, dict) and isinstance(base[key], dict):
            _check_known(value, base[key], path, dotted + ".")


def replace(cfg: Config, section: str, **changes: Any) -> Config:
    """A copy of `cfg` with some keys of one section changed (tests and live tuning use this)."""
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **changes)})
