"""Station configuration and product profiles (TOML), validated at start-up.

Two files:

- the **station config** (`station.toml`, see station.example.toml): who and where the
  station is, its database, the IMU and fixture links, the MES push URL and the web server;
- a **product profile** (`profiles/*.toml`, see profiles/default.toml): how one product
  is calibrated (sequences and their order, windows, rates, settling, stillness, retries,
  PASS/FAIL limits, verification pass).

Every problem raises `ConfigError` naming the file and the key, Starlette style:
`profiles/x.toml: Config 'motion.rate_dps' is missing, and has no default.`
Unknown keys are errors too (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import hashlib
import ipaddress
import json
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, get_args

from station.srt.earth import Site
from station.srt.measurements import Averaging, GyroBiasMode
from station.srt.params import ALL_GROUPS, ALL_NAMES, GROUP_OF
from station.srt.sequences import SEQUENCES, Sequence, SequenceError

_MISSING = object()
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PROFILE = REPO_ROOT / "profiles" / "default.toml"
IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network
#: [windows] averaging: the averaging methods of station.srt.measurements.
AVERAGING_METHODS: tuple[str, ...] = get_args(Averaging)
#: [processing] gyro_bias: the gyro-bias modes of station.srt.measurements but `none`
#: (trusting the coefficients is for offline processing, not for a station's run).
PROFILE_GYRO_BIAS: tuple[str, ...] = tuple(m for m in get_args(GyroBiasMode) if m != "none")


class OnFail(StrEnum):
    """What a failed row of a verdict table does to the run (station.verdict); the
    profile's `[limits] inconsistent_fit` chooses it for an inconsistent fit."""

    FAIL = "fail"
    APPROVAL = "approval"  # the run may pass once an engineer approves


#: [limits] inconsistent_fit: an inconsistent fit fails the run, or asks for an approval.
INCONSISTENT_FIT: tuple[str, ...] = tuple(str(o) for o in OnFail)

#: The profile's noise limits ([limits.noise]): key -> (figure in the result's `noise`
#: object, title, unit, its is-an-upper-bound flag or "").
NOISE_LIMITS: dict[str, tuple[str, str, str, str]] = {
    "arw_max_deg_rt_h": ("arw_deg_rt_h", "gyro angle random walk", "deg/rt(h)", ""),
    "vrw_max_mps_rt_h": ("vrw_mps_rt_h", "accelerometer velocity random walk", "m/s/rt(h)",
                         ""),
    "gyro_bias_instability_max_deg_h": ("gyro_bias_instability_deg_h",
                                        "gyro bias instability", "deg/h",
                                        "gyro_bias_instability_is_bound"),
    "accel_bias_instability_max_ug": ("accel_bias_instability_ug",
                                      "accelerometer bias instability", "ug",
                                      "accel_bias_instability_is_bound"),
}
#: [limits.noise] keys.
NOISE_LIMIT_KEYS: tuple[str, ...] = tuple(NOISE_LIMITS)


#: `[web] request_timeout_s`: seconds a client may take to send a request's headers and
#: body (app/middleware/read_timeout.py; a full run's push of tens of MB to the fleet takes a
#: few seconds on the line network).
DEFAULT_REQUEST_TIMEOUT_S = 30.0

#: Every key each table of a station config accepts ("" the top level; [imu] / [[slots]]
#: and [fixture] are ImuSettings' and FixtureSettings' fields). A loader reading a key not
#: listed here is a programming error; docs/formats.md section 8 lists each (a test).
STATION_KEYS: dict[str, tuple[str, ...]] = {
    "": ("station", "site", "imu", "slots", "fixture", "mes", "fleet", "web", "storage"),
    "station": ("name", "database", "profile"),
    "site": ("latitude_deg", "height_m", "fixture_heading_deg", "gravity_mps2"),
    "mes": ("url",), "fleet": ("url", "token"),
    "web": ("host", "port", "trusted_proxies", "behind_tls", "secure_cookies",
            "request_timeout_s"),
    "storage": ("keep_raw_days", "raw_buffer_s"),
}
#: The same for a product profile (section 9); G stands for a parameter group, P for a
#: parameter name.
PROFILE_KEYS: dict[str, tuple[str, ...]] = {
    "": ("profile", "sequences", "motion", "windows", "stillness", "retries", "processing",
         "limits", "verification"),
    "profile": ("name", "version", "model"),
    "sequences": ("order", "custom", "optimise_schedule"),
    "sequences.custom": ("id", "inner_deg", "outer_deg", "rotations"),
    "motion": ("rate_dps", "acc_dps2", "travel_rate_dps", "travel_acc_dps2", "settle_s"),
    "windows": ("length_s", "averaging"),
    "stillness": ("window_s", "max_rate_dps", "max_accel_std_mps2", "timeout_s"),
    "retries": ("max_attempts",),
    "processing": ("iterations", "g_sensitivity", "gyro_bias", "birge", "held_prior"),
    "processing.held_prior": ("G",),
    "limits": ("residual_rms_max_mps2", "inconsistent_fit", "groups", "params", "noise"),
    "limits.noise": NOISE_LIMIT_KEYS,
    "limits.groups.G": ("max_abs", "max_sigma"), "limits.params.P": ("max_abs", "max_sigma"),
    "verification": ("enabled", "groups", "params"),
    "verification.groups.G": ("max_abs",), "verification.params.P": ("max_abs",),
}


class ConfigError(ValueError):
    """A configuration file is missing, unreadable or holds a wrong value."""


class _Table:
    """Typed access to one TOML table that remembers which keys were read."""

    def __init__(self, data: Mapping[str, Any], source: str, prefix: str = "",
                 keys: Mapping[str, tuple[str, ...]] | None = None) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: Config '{prefix.rstrip('.')}' must be a table.")
        self.data = data
        self.source = source
        self.prefix = prefix
        self.used: set[str] = set()
        self.keys = keys  # STATION_KEYS or PROFILE_KEYS: what each table may hold
        # The table's name without array indices: sequences.custom[0]. -> sequences.custom
        accepts = None if keys is None else keys.get(re.sub(r"\[\d+\]", "", prefix)[:-1])
        # A table keyed by group or parameter names (G, P) is checked by its loader.
        self.accepts = None if accepts in (None, ("G",), ("P",)) else accepts

    def _name(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def error(self, key: str, expected: str, value: Any = _MISSING) -> ConfigError:
        got = "" if value is _MISSING else f", got {value!r}"
        return ConfigError(f"{self.source}: Config '{self._name(key)}' must be {expected}{got}.")

    def get(self, key: str, default: Any = _MISSING) -> Any:
        assert self.accepts is None or key in self.accepts, \
            f"config.py reads {self._name(key)!r}: add it to its table of keys"
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise ConfigError(
                f"{self.source}: Config '{self._name(key)}' is missing, and has no default."
            )
        return default

    def table(self, key: str, required: bool = False) -> _Table:
        value = self.get(key, _MISSING if required else {})
        if not isinstance(value, Mapping):
            raise self.error(key, "a table", value)
        return _Table(value, self.source, f"{self._name(key)}.", self.keys)

    def string(self, key: str, default: Any = _MISSING) -> str:
        v = self.get(key, default)
        if not isinstance(v, str) or not v.strip():
            raise self.error(key, "a non-empty string", v)
        return v

    def opt_string(self, key: str) -> str | None:
        v = self.get(key, None)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self.error(key, "a string", v)
        return v or None

    def number(
        self, key: str, default: Any = _MISSING, *, min: float | None = None,
        positive: bool = False, max: float | None = None,
    ) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.error(key, "a number", v)
        v = float(v)
        if positive and not v > 0:
            raise self.error(key, "a number > 0", v)
        if min is not None and v < min:
            raise self.error(key, f"a number >= {min:g}", v)
        if max is not None and v > max:
            raise self.error(key, f"a number <= {max:g}", v)
        return v

    def integer(self, key: str, default: Any = _MISSING, *, min: int | None = None) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(key, "an integer", v)
        if min is not None and v < min:
            raise self.error(key, f"an integer >= {min}", v)
        return v

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise self.error(key, "true or false", v)
        return v

    def choice(self, key: str, options: tuple[str, ...], default: Any = _MISSING) -> str:
        v = self.get(key, default)
        if v not in options:
            raise self.error(key, "one of " + ", ".join(repr(o) for o in options), v)
        return v

    def finish(self) -> None:
        """Raise for any key that was never read: a typo or a misplaced setting."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(
                f"{self.source}: unknown Config '{self._name(unknown[0])}'"
                + (f" (and {', '.join(self._name(k) for k in unknown[1:])})" if unknown[1:]
                   else "")
                + ": check the spelling and the table it is in."
            )


def _read_toml(path: str | Path, what: str) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {p} not found: give an existing TOML file.")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


# -- product profile ------------------------------------------------------------------


@dataclass(frozen=True)
class Limit:
    """PASS/FAIL limit of one parameter, SI units; None: not checked."""

    max_abs: float | None
    max_sigma: float | None


@dataclass(frozen=True)
class Profile:
    """How one product is calibrated. Angles deg, rates deg/s, times s (IMU clock)."""

    name: str
    version: int
    model: str | None
    sequences: tuple[Sequence, ...]  # in the profile's (naive) order
    optimise_schedule: bool
    rate_dps: float  # rotation rate during a sequence
    acc_dps2: float
    travel_rate_dps: float  # moves between sequences
    travel_acc_dps2: float
    window_s: float  # each stationary averaging window
    averaging: str
    settle_s: float  # after in-position, before stillness check
    still_window_s: float  # stillness is judged over this much data
    still_gyro_dps: float  # max |mean angular rate| to count as still
    still_accel_mps2: float  # max std of specific force per axis to count as still
    still_timeout_s: float  # give up waiting for stillness after this (IMU clock)
    max_attempts: int  # per sequence, including the first
    iterations: int  # solver iterations (docs/srt-math.md section 8)
    limits: dict[str, Limit]  # by parameter name
    residual_rms_max_mps2: float | None
    verification: bool
    verification_max_abs: dict[str, float]  # by parameter name, SI
    body: dict[str, Any] = field(default_factory=dict, compare=False)  # as loaded
    processing: ProcessingSettings = field(default_factory=lambda: ProcessingSettings())
    #: What an inconsistent fit (chi-square test) does: "fail" or "approval".
    inconsistent_fit: str = "fail"
    #: [limits.noise]: NOISE_LIMITS key -> limit in that key's unit.
    noise_limits: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """The profile as loaded (a JSON-able dict that `profile_from_dict` accepts)."""
        return json.loads(json.dumps(self.body))

    def sha256(self) -> str:
        return hashlib.sha256(json.dumps(self.body, sort_keys=True).encode()).hexdigest()

    def sequence_keys(self) -> list[str]:
        return [f"s{i}" for i in range(len(self.sequences))]


@dataclass(frozen=True)
class ProcessingSettings:
    """The profile's [processing] choices of the computation (docs/srt-math-extensions.md).

    g_sensitivity : estimate the gyro g-sensitivity group (gxx ... gzz).
    gyro_bias : "drift" (bias modelled over each sequence from both windows) or
        "start_window" (the start window's bias for the whole sequence).
    birge : widen the sigmas when the scatter exceeds the noise model.
    held_prior_sigma : prior one-sigma (SI) of each parameter the sequences cannot
        separate, by name: [processing.held_prior] in display units per group; by default
        a unit that passes the profile's max_abs limit, uniform within +/- max_abs, i.e.
        max_abs / sqrt(3) (the computation's own default where the profile sets none).
    """

    g_sensitivity: bool = False
    gyro_bias: str = "drift"
    birge: bool = True
    held_prior_sigma: dict[str, float] = field(default_factory=dict)


def _group_limits(t: _Table, what: str) -> dict[str, dict[str, float]]:
    """{param: {"max_abs": SI, "max_sigma": SI}} from [X.groups.G] and [X.params.P] tables,
    both in display units (ppm, urad, ug), the parameter tables overriding their group's."""
    out: dict[str, dict[str, float]] = {n: {} for n in ALL_NAMES}
    groups = t.table("groups")
    known_groups = {g.key: g for g in ALL_GROUPS}
    for gkey in groups.data:
        if gkey not in known_groups:
            raise groups.error(gkey, "a parameter group: " + ", ".join(known_groups))
        g = known_groups[gkey]
        gt = groups.table(gkey)
        vals = {k: gt.number(k, None, positive=True) if k in gt.data else None
                for k in ("max_abs", "max_sigma")}
        gt.finish()
        for n in g.names:
            for k, v in vals.items():
                if v is not None:
                    out[n][k] = v * g.display_scale
    groups.finish()
    params = t.table("params")
    for pname in params.data:
        if pname not in GROUP_OF:
            raise params.error(pname, "an SRT parameter name: " + " ".join(ALL_NAMES))
        pt = params.table(pname)
        for k in ("max_abs", "max_sigma"):
            if k in pt.data:
                out[pname][k] = pt.number(k, positive=True) * GROUP_OF[pname].display_scale
        pt.finish()
    params.finish()
    del what
    return out


def profile_from_dict(data: Mapping[str, Any], source: str = "profile") -> Profile:
    """Validate a profile (the parsed TOML); raises ConfigError naming the key."""
    root = _Table(data, source, keys=PROFILE_KEYS)
    prof = root.table("profile", required=True)
    name = prof.string("name")
    version = prof.integer("version", min=1)
    model = prof.opt_string("model")
    prof.finish()

    st = root.table("sequences", required=True)
    custom: dict[str, Sequence] = {}
    custom_list = st.get("custom", [])
    if not isinstance(custom_list, list):
        raise st.error("custom", "an array of tables [[sequences.custom]]", custom_list)
    for i, c in enumerate(custom_list):
        ct = _Table(c, source, f"sequences.custom[{i}].", PROFILE_KEYS)
        sid = ct.string("id")
        spec = {"id": sid, "inner_deg": ct.number("inner_deg"),
                "outer_deg": ct.number("outer_deg"), "rotations": ct.get("rotations")}
        ct.finish()
        try:
            custom[sid] = Sequence.from_dict(spec)
        except SequenceError as e:
            raise ConfigError(f"{source}: Config 'sequences.custom[{i}]': {e}") from None
    order = st.get("order")
    if not isinstance(order, list) or not order or not all(isinstance(o, str) for o in order):
        raise st.error("order", "a non-empty array of sequence ids (strings)", order)
    seqs = []
    for sid in order:
        if sid in custom:
            seqs.append(custom[sid])
        elif sid in SEQUENCES:
            seqs.append(SEQUENCES[sid])
        else:
            raise st.error(
                "order", f"Table 1 ids or ids of [[sequences.custom]]; unknown id {sid!r} in",
                order,
            )
    optimise = st.boolean("optimise_schedule", True)
    st.finish()

    mo = root.table("motion")
    rate = mo.number("rate_dps", 30.0, positive=True)
    acc = mo.number("acc_dps2", 60.0, positive=True)
    travel_rate = mo.number("travel_rate_dps", 60.0, positive=True)
    travel_acc = mo.number("travel_acc_dps2", 120.0, positive=True)
    settle = mo.number("settle_s", 1.0, min=0.0)
    mo.finish()

    wi = root.table("windows")
    window_s = wi.number("length_s", 10.0, positive=True)
    averaging = wi.choice("averaging", AVERAGING_METHODS, "mean")
    wi.finish()

    sl = root.table("stillness")
    still_window = sl.number("window_s", 0.5, positive=True)
    still_gyro = sl.number("max_rate_dps", 0.05, positive=True)
    still_accel = sl.number("max_accel_std_mps2", 0.02, positive=True)
    still_timeout = sl.number("timeout_s", 30.0, positive=True)
    sl.finish()

    rt = root.table("retries")
    max_attempts = rt.integer("max_attempts", 3, min=1)
    rt.finish()

    pr = root.table("processing")
    iterations = pr.integer("iterations", 3, min=1)
    g_sensitivity = pr.boolean("g_sensitivity", False)
    gyro_bias = pr.choice("gyro_bias", PROFILE_GYRO_BIAS, "drift")
    birge = pr.boolean("birge", True)
    hp = pr.table("held_prior")
    held_display: dict[str, float] = {}
    known = {g.key: g for g in ALL_GROUPS}
    for gkey in hp.data:
        if gkey not in known:
            raise hp.error(gkey, "a parameter group: " + ", ".join(known))
        held_display[gkey] = hp.number(gkey, positive=True)
    hp.finish()
    pr.finish()

    li = root.table("limits")
    residual = li.number("residual_rms_max_mps2", None, positive=True) \
        if "residual_rms_max_mps2" in li.data else None
    inconsistent_fit = li.choice("inconsistent_fit", INCONSISTENT_FIT, "fail")
    lim = _group_limits(li, "limits")
    nt = li.table("noise")
    noise_limits = {k: nt.number(k, positive=True) for k in NOISE_LIMIT_KEYS if k in nt.data}
    nt.finish()
    li.finish()
    limits = {n: Limit(v.get("max_abs"), v.get("max_sigma")) for n, v in lim.items()}
    held_prior: dict[str, float] = {}
    for g in ALL_GROUPS:
        for n in g.names:
            if g.key in held_display:
                held_prior[n] = held_display[g.key] * g.display_scale
            elif limits[n].max_abs is not None:  # uniform within +/- max_abs
                held_prior[n] = float(limits[n].max_abs) / 3.0**0.5

    ve = root.table("verification")
    verification = ve.boolean("enabled", False)
    vlim = _group_limits(ve, "verification")
    ve.finish()
    for n, v in vlim.items():
        if "max_sigma" in v:
            raise ConfigError(
                f"{source}: Config 'verification' limits take only max_abs (residual error "
                f"after compensation), not max_sigma (for {n})."
            )
    root.finish()
    return Profile(
        name=name, version=version, model=model, sequences=tuple(seqs),
        optimise_schedule=optimise, rate_dps=rate, acc_dps2=acc,
        travel_rate_dps=travel_rate, travel_acc_dps2=travel_acc, window_s=window_s,
        averaging=averaging, settle_s=settle, still_window_s=still_window,
        still_gyro_dps=still_gyro, still_accel_mps2=still_accel,
        still_timeout_s=still_timeout, max_attempts=max_attempts, iterations=iterations,
        limits=limits, residual_rms_max_mps2=residual, verification=verification,
        verification_max_abs={n: v["max_abs"] for n, v in vlim.items() if "max_abs" in v},
        body=json.loads(json.dumps(dict(data))),
        processing=ProcessingSettings(g_sensitivity, gyro_bias, birge, held_prior),
        inconsistent_fit=inconsistent_fit, noise_limits=noise_limits,
    )


def load_profile(path: str | Path | None = None) -> Profile:
    """Load and validate a product profile (default: profiles/default.toml)."""
    p = Path(path) if path is not None else DEFAULT_PROFILE
    return profile_from_dict(_read_toml(p, "product profile"), str(p))


def profile_with(profile: Profile, **changes: Any) -> Profile:
    """A copy of `profile` with some top-level settings replaced in its body, re-validated.

    `changes` are dotted TOML keys: `profile_with(p, **{"windows.length_s": 2.0})`.
    """
    body = json.loads(json.dumps(profile.body))
    for dotted, value in changes.items():
        node = body
        *parents, last = dotted.split(".")
        for k in parents:
            node = node.setdefault(k, {})
        node[last] = value
    return profile_from_dict(body, f"{profile.name} (modified)")


# -- station config -------------------------------------------------------------------


@dataclass(frozen=True)
class StationConfig:
    station_name: str
    site: Site
    database: Path
    imu: Any  # station.imu.settings.ImuSettings: the first slot's
    fixture: Any  # station.fixture.settings.FixtureSettings
    profile: Path
    mes_url: str | None
    web_host: str
    web_port: int
    #: Reverse proxies whose X-Forwarded-For / Forwarded headers name the client.
    web_trusted_proxies: tuple[str, ...] = ()
    #: The browser reaches the station over https (a TLS reverse proxy): HSTS is sent.
    web_behind_tls: bool = False
    #: Cookies marked Secure (default: as `web_behind_tls`).
    web_secure_cookies: bool = False
    #: Seconds a client may take to send a request's headers and body (slow clients).
    web_request_timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S
    fleet_url: str | None = None  # the fleet server this station pushes its runs to
    fleet_token: str | None = None  # its push token (`srt-station fleet token create`)
    source: str = ""
    body: dict[str, Any] = field(default_factory=dict, compare=False)
    #: The fixture's slots, one ImuSettings each (slot 1 first); `[imu]` alone is one slot.
    slots: tuple[Any, ...] = ()
    #: `[storage] raw_buffer_s`: IMU data (s) a run keeps in memory while its database
    #: cannot be written (locked by another program, its disk full) before it stops.
    raw_buffer_s: float = 600.0
    #: `[storage] keep_raw_days`: `serve` prunes the raw data of runs ended longer ago
    #: that the fleet holds (station.mes.retention); None: only `db prune` does.
    keep_raw_days: float | None = None


def station_config_from_dict(data: Mapping[str, Any], source: str = "station config",
                             base_dir: Path | None = None) -> StationConfig:
    """Validate a station config; relative paths are relative to `base_dir`."""
    base = base_dir or Path.cwd()
    root = _Table(data, source, keys=STATION_KEYS)
    stt = root.table("station", required=True)
    name = stt.string("name")
    db = Path(stt.string("database", "var/station.db"))
    profile = Path(stt.string("profile", str(DEFAULT_PROFILE)))
    stt.finish()
    si = root.table("site", required=True)
    site = Site(
        latitude_deg=si.number("latitude_deg", min=-90.0, max=90.0),
        height_m=si.number("height_m", 0.0),
        fixture_heading_deg=si.number("fixture_heading_deg", 0.0),
        gravity_mps2=si.number("gravity_mps2", None, positive=True)
        if "gravity_mps2" in si.data else None,
    )
    si.finish()
    slots = _slots(root, source)
    fix_t = root.table("fixture", required=True)
    fixture = _fixture_settings(dict(fix_t.data), source)
    mes = root.table("mes")
    mes_url = mes.opt_string("url")
    if mes_url is not None and not mes_url.startswith(("http://", "https://")):
        raise mes.error("url", "an http:// or https:// URL", mes_url)
    mes.finish()
    fleet = root.table("fleet")
    fleet_url = fleet.opt_string("url")
    fleet_token = fleet.opt_string("token")
    if fleet_url is not None and not fleet_url.startswith(("http://", "https://")):
        raise fleet.error("url", "an http:// or https:// URL", fleet_url)
    if (fleet_url is None) != (fleet_token is None):
        raise ConfigError(
            f"{source}: Config 'fleet.url' and 'fleet.token' go together: the token is the "
            "station's push token (`srt-station fleet token create NAME --scope push` on the "
            "fleet).")
    fleet.finish()
    web = root.table("web")
    host = web.string("host", "127.0.0.1")
    port = web.integer("port", 8000, min=1)
    proxies = web.get("trusted_proxies", [])
    if not isinstance(proxies, list) or not all(isinstance(p, str) for p in proxies):
        raise web.error("trusted_proxies", 'an array of addresses, e.g. ["127.0.0.1"]', proxies)
    try:
        ip_networks(proxies)
    except ValueError as e:
        raise ConfigError(f"{source}: Config 'web.trusted_proxies': {e}.") from None
    behind_tls = web.boolean("behind_tls", False)
    secure_cookies = web.boolean("secure_cookies", behind_tls)
    request_timeout_s = web.number("request_timeout_s", DEFAULT_REQUEST_TIMEOUT_S, positive=True)
    if behind_tls and not proxies:
        raise ConfigError(
            f"{source}: Config 'web.behind_tls' needs 'web.trusted_proxies': the address of "
            "the TLS reverse proxy (e.g. [\"127.0.0.1\"]), or every client would appear as "
            "the proxy and one client's failed logins would lock out all.")
    web.finish()
    storage = root.table("storage")
    raw_buffer_s = storage.number("raw_buffer_s", 600.0, positive=True)
    keep_raw_days = (storage.number("keep_raw_days", positive=True)
                     if "keep_raw_days" in storage.data else None)
    if keep_raw_days is not None and fleet_url is None:
        raise ConfigError(
            f"{source}: Config 'storage.keep_raw_days' needs [fleet] url and token: raw data "
            "are pruned only once the fleet holds them")
    storage.finish()
    root.finish()
    return StationConfig(
        station_name=name, site=site,
        database=db if db.is_absolute() else base / db,
        imu=slots[0], slots=slots, fixture=fixture,
        profile=profile if profile.is_absolute() else base / profile,
        mes_url=mes_url, web_host=host, web_port=port, web_trusted_proxies=tuple(proxies),
        web_behind_tls=behind_tls, web_secure_cookies=secure_cookies,
        web_request_timeout_s=request_timeout_s, fleet_url=fleet_url,
        fleet_token=fleet_token, raw_buffer_s=raw_buffer_s, keep_raw_days=keep_raw_days,
        source=source, body=_without_secrets(data),
    )


def _without_secrets(data: Mapping[str, Any]) -> dict[str, Any]:
    """The config as recorded with each run (its hash): the fleet token is a credential,
    not configuration; rotating it must not change the runs' configuration version."""
    body = json.loads(json.dumps(dict(data)))
    if isinstance(body.get("fleet"), dict):
        body["fleet"].pop("token", None)
    return body


def ip_networks(entries: Iterable[str]) -> tuple[IPNetwork, ...]:
    """`["127.0.0.1", "10.0.0.0/8", "::1"]` -> networks; ValueError names a bad entry."""
    out = []
    for entry in entries:
        try:
            out.append(ipaddress.ip_network(entry.strip(), strict=False))
        except ValueError:
            raise ValueError(
                f"{entry!r} is not an IP address or network (e.g. 127.0.0.1 or 10.0.0.0/8)"
            ) from None
    return tuple(out)


def _slots(root: _Table, source: str) -> tuple[Any, ...]:
    """The fixture's slots: `[[slots]]` tables (serial port, codec, rate each), or one
    `[imu]` table meaning one slot (docs/formats.md, the station config)."""
    if "slots" in root.data and "imu" in root.data:
        raise ConfigError(f"{source}: Config has both [imu] and [[slots]]: a fixture with "
                          "several units lists each slot as [[slots]]; remove [imu]")
    if "slots" not in root.data:
        imu_t = root.table("imu", required=True)
        return (_imu_settings(dict(imu_t.data), source, "imu"),)
    tables = root.get("slots")
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise root.error("slots", "[[slots]] tables (one per slot, each with its port)",
                         tables)
    if not tables:
        raise ConfigError(f"{source}: Config 'slots' lists no slot: give one [[slots]] "
                          "table per slot of the fixture (port, codec, sample_rate_hz)")
    slots = tuple(_imu_settings(dict(t), source, f"slots[{i}]")
                  for i, t in enumerate(tables, start=1))
    seen: dict[str, int] = {}
    for i, s in enumerate(slots, start=1):
        if s.port in seen:
            raise ConfigError(f"{source}: Config 'slots[{i}].port': {s.port!r} is already "
                              f"the port of slot {seen[s.port]}: each slot has its own "
                              "serial line")
        seen[s.port] = i
    return slots


def _imu_settings(data: dict[str, Any], source: str, where: str = "imu") -> Any:
    from station.imu.settings import ImuSettings  # written by the imu part

    try:
        return ImuSettings.from_dict(data)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{source}: Config '{where}': {e}") from None


def _fixture_settings(data: dict[str, Any], source: str) -> Any:
    from station.fixture.settings import FixtureSettings, FixtureSettingsError

    try:
        return FixtureSettings.from_dict(data)
    except FixtureSettingsError as e:
        raise ConfigError(f"{source}: Config 'fixture': {e}") from None


def load_station_config(path: str | Path) -> StationConfig:
    p = Path(path)
    return station_config_from_dict(_read_toml(p, "station config"), str(p), p.parent)


def config_hash(*bodies: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of the given configuration bodies (recorded per run)."""
    h = hashlib.sha256()
    for b in bodies:
        h.update(json.dumps(b, sort_keys=True, default=str).encode())
    return h.hexdigest()
