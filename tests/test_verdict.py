"""The judge of a run (station.verdict): table tests of every verdict, check and reason."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest

from station.config import load_profile, profile_with
from station.srt.params import PARAM_NAMES
from station.verdict import (
    NOT_JUDGED_REASON,
    TABLE_VERSION,
    OnFail,
    Verdict,
    VerdictTable,
    judge,
    judge_parameter,
    not_judged,
    residual_check,
    verification_checks,
)

PPM = 1e-6
UG = 1e-6 * 9.80665


@dataclass
class Result:
    """The three fields of a ProcessResult the judge reads."""

    errors: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PARAM_NAMES, 0.0))
    sigma: dict[str, float | None] = field(
        default_factory=lambda: dict.fromkeys(PARAM_NAMES, 1e-7))
    residual_rms_mps2: float = 1e-6


# The default profile: |value| <= 5000 ppm (2000 for asymmetries, 10000 ug for accel
# biases), sigma <= 200 of the same unit, residual RMS <= 2e-3 m/s^2.
@pytest.mark.parametrize(
    ("name", "value", "sigma", "max_abs", "max_sigma", "verdict", "reason"),
    [
        ("kxx", 100 * PPM, 1 * PPM, 5000 * PPM, 200 * PPM, Verdict.PASS,
         "kxx = 100 ppm is within +/-5e+03 ppm, uncertainty 1 ppm within 200 ppm"),
        ("kxx", -5000 * PPM, 200 * PPM, 5000 * PPM, 200 * PPM, Verdict.PASS,  # on the limit
         "kxx = -5e+03 ppm is within +/-5e+03 ppm, uncertainty 200 ppm within 200 ppm"),
        ("kxx", 6000 * PPM, 1 * PPM, 5000 * PPM, 200 * PPM, Verdict.FAIL,
         "kxx = 6e+03 ppm exceeds the limit of +/-5e+03 ppm"),
        ("kxx", -6000 * PPM, 1 * PPM, 5000 * PPM, 200 * PPM, Verdict.FAIL,
         "kxx = -6e+03 ppm exceeds the limit of +/-5e+03 ppm"),
        ("lx", 1 * UG, 300 * UG, 10000 * UG, 200 * UG, Verdict.FAIL,
         "lx uncertainty 300 ug exceeds the limit of 200 ug"),
        ("nxy", 6000 * PPM, 300 * PPM, 5000 * PPM, 200 * PPM, Verdict.FAIL,
         "nxy = 6e+03 urad exceeds the limit of +/-5e+03 urad; nxy uncertainty 300 urad "
         "exceeds the limit of 200 urad"),
        ("kxx", 6000 * PPM, 1 * PPM, None, 200 * PPM, Verdict.PASS,
         "uncertainty 1 ppm within 200 ppm"),
        ("kxx", 6000 * PPM, 300 * PPM, None, None, Verdict.NO_LIMIT,
         "kxx has no limit in the profile"),
        ("kxx", 0.0, None, 5000 * PPM, 200 * PPM, Verdict.NOT_OBSERVABLE,
         "kxx is not observable with this profile's sequences: it is held at zero, not "
         "calibrated (add sequences that excite it)"),
        ("kxx", 0.0, None, None, None, Verdict.NOT_OBSERVABLE, None),  # even without limits
        ("kxx", 0.0, float("nan"), 5000 * PPM, None, Verdict.NOT_OBSERVABLE, None),
    ],
)
def test_parameter_rows(name, value, sigma, max_abs, max_sigma, verdict, reason):
    row = judge_parameter(name, value, sigma, max_abs, max_sigma)
    assert row.verdict == verdict
    if reason is not None:
        assert row.reason == reason
    assert (row.max_abs, row.max_sigma) == (max_abs, max_sigma)


def test_parameter_row_carries_its_units():
    row = judge_parameter("lx", 5 * UG, 1 * UG, None, None)
    assert (row.group, row.unit, row.display_unit) == ("accel_bias", "m/s^2", "ug")
    assert row.display(row.value) == pytest.approx(5.0)
    other = judge_parameter("zz_new", 1.0, 0.1, None, None)  # a name with no group: SI
    assert (other.group, other.display_scale, other.verdict) == ("other", 1.0,
                                                                 Verdict.NO_LIMIT)


@pytest.mark.parametrize(
    ("residual", "limit", "verdict"),
    [(1e-3, 2e-3, Verdict.PASS), (2e-3, 2e-3, Verdict.PASS), (3e-3, 2e-3, Verdict.FAIL),
     (3e-3, None, Verdict.NO_LIMIT), (float("nan"), 2e-3, Verdict.FAIL)],
)
def test_residual_check(residual, limit, verdict):
    c = residual_check(residual, limit)
    assert (c.name, c.verdict, c.on_fail) == ("residual_rms", verdict, OnFail.FAIL)
    if verdict == Verdict.FAIL and residual == residual:
        assert c.reason == ("fit residual 0.003 m/s^2 RMS exceeds 0.002 m/s^2: the unit does "
                            "not follow the error model (loose mounting, temperature drift?)")


def test_verification_checks():
    checks = verification_checks({"kxx": 10 * PPM, "lx": 50 * UG},
                                 {"kxx": 12 * PPM, "lx": -20 * UG})
    assert [(c.name, c.verdict) for c in checks] == [("verification.kxx", Verdict.FAIL),
                                                     ("verification.lx", Verdict.PASS)]
    assert checks[0].reason == "verification: kxx left 12 ppm after compensation, limit 10 ppm"


def test_default_profile_all_within_limits_passes():
    table = judge(load_profile(), Result())
    assert table.passed is True and table.reasons == [] and table.judged
    assert [p.name for p in table.parameters] == list(PARAM_NAMES)
    assert {p.verdict for p in table.parameters} == {Verdict.PASS}
    assert [c.name for c in table.checks] == ["residual_rms"]


def test_unobservable_parameters_fail_the_run_with_one_reason_naming_them():
    r = Result()
    r.sigma.update(kxxx=None, kyyy=None)
    r.errors["kzz"] = 9000 * PPM
    table = judge(load_profile(), r)
    assert table.passed is False
    assert table.parameter("kxxx").verdict == Verdict.NOT_OBSERVABLE
    assert table.reasons == [
        "not observable with this profile's sequences (add sequences): kxxx, kyyy",
        "kzz = 9e+03 ppm exceeds the limit of +/-5e+03 ppm",
    ]


def test_residual_failure_alone_fails_the_run():
    table = judge(load_profile(), Result(residual_rms_mps2=5e-3))
    assert table.passed is False and len(table.reasons) == 1
    assert {p.verdict for p in table.parameters} == {Verdict.PASS}


def test_rows_follow_the_result_not_a_fixed_list():
    r = Result(errors={"kxx": 1 * PPM, "gxx": 1e-6}, sigma={"kxx": 1e-7, "gxx": 1e-8})
    profile = profile_with(load_profile(), **{"limits.residual_rms_max_mps2": 1.0})
    table = judge(profile, r)
    assert [p.name for p in table.parameters] == ["kxx", "gxx"]
    assert table.parameter("gxx").verdict == Verdict.NO_LIMIT  # no limit for it yet
    assert table.passed is True


def test_no_limits_at_all_gives_no_limit_rows_and_passes():
    body = load_profile().as_dict()
    body["limits"] = {}
    from station.config import profile_from_dict

    table = judge(profile_from_dict(body), Result())
    assert {p.verdict for p in table.parameters} == {Verdict.NO_LIMIT}
    assert table.checks[0].verdict == Verdict.NO_LIMIT and table.passed is True


def test_verification_limits_join_the_table():
    profile = profile_with(load_profile(), **{"verification.enabled": True,
                                              "verification.params.kxx.max_abs": 5.0})
    left = dict.fromkeys(PARAM_NAMES, 0.0) | {"kxx": 8 * PPM}
    table = judge(profile, Result(), verification_left=left)
    assert table.passed is False
    assert table.reasons == ["verification: kxx left 8 ppm after compensation, limit 5 ppm"]
    assert table.verdicts()["verification.kxx"] == "fail"
    assert judge(profile, Result()).passed is True  # not judged without the pass


def test_approval_checks_hold_the_run_until_an_engineer_approves():
    from dataclasses import replace

    from station.verdict import CheckVerdict

    table = judge(load_profile(), Result())
    soft = CheckVerdict("consistency", "fit consistency", "", 40.0, 10.0, Verdict.FAIL,
                        "the fit is inconsistent", OnFail.APPROVAL)
    waiting = VerdictTable(table.parameters, (*table.checks, soft))
    assert waiting.passed is False and waiting.awaiting_approval
    assert waiting.needs_approval == [soft] and waiting.reasons == ["the fit is inconsistent"]
    approved = VerdictTable(table.parameters, (*table.checks, replace(soft, approved_by="ada")))
    assert approved.passed is True and not approved.needs_approval and approved.reasons == []
    assert VerdictTable.from_dict(approved.as_dict()) == approved
    # A row no approval can lift keeps the run failed, approval rows or not.
    hard = replace(soft, name="hard", on_fail=OnFail.FAIL, reason="hard")
    both = VerdictTable(table.parameters, (*table.checks, soft, hard))
    assert both.passed is False and not both.awaiting_approval


def test_table_round_trips_through_json():
    r = Result()
    r.sigma["kxxx"] = None
    r.errors["lx"] = 20000 * UG
    table = judge(load_profile(), r, verification_left=dict.fromkeys(PARAM_NAMES, 0.0))
    d = json.loads(json.dumps(table.as_dict(), allow_nan=False))
    assert d["version"] == TABLE_VERSION and d["passed"] is False
    assert d["reasons"] == table.reasons
    back = VerdictTable.from_dict(d)
    assert back == table and back.reasons == table.reasons
    assert back.parameter("kxxx").verdict is Verdict.NOT_OBSERVABLE


def test_fields_a_newer_version_adds_are_skipped_on_read():
    d = judge(load_profile(), Result()).as_dict()
    d["parameters"][0]["drift_per_hour"] = 1.0
    d["checks"][0]["severity"] = "high"
    assert VerdictTable.from_dict(d) == judge(load_profile(), Result())


@pytest.mark.parametrize("bad", [{"version": 99, "parameters": []}, {"parameters": []},
                                 {"version": 1, "parameters": [{"name": "kxx"}]},
                                 {"version": 1, "parameters": [], "checks": [{"x": 1}]}, []])
def test_unreadable_tables_are_refused_with_a_message(bad):
    with pytest.raises(ValueError, match="verdict table"):
        VerdictTable.from_dict(bad)


def test_not_judged_table_keeps_values_and_judges_nothing():
    table = not_judged({"kxx": 6000 * PPM, "kyy": 0.0}, {"kxx": 1e-7})
    assert table.passed is None and not table.judged and table.reasons == []
    assert {p.verdict for p in table.parameters} == {Verdict.NOT_JUDGED}
    assert table.parameter("kxx").reason == NOT_JUDGED_REASON
    assert table.parameter("kyy").sigma is None


@dataclass
class FitResult(Result):
    """A result with the chi-square test and the noise figures the judge also reads."""

    chi2: float = 90.0
    dof: int = 95
    p_value: float = 0.6
    consistent: bool = True
    birge_ratio: float = (90.0 / 95) ** 0.5
    sigma_scale: float = 1.0
    noise: dict | None = None


def test_consistency_row_follows_the_test_and_the_profile_setting():
    assert [c.name for c in judge(load_profile(), FitResult()).checks] == [
        "residual_rms", "fit_consistency"]
    ok = judge(load_profile(), FitResult()).checks[1]
    assert ok.verdict == Verdict.PASS and ok.value == 0.6
    bad = FitResult(chi2=849.0, dof=53, p_value=1e-150, consistent=False,
                    birge_ratio=(849 / 53) ** 0.5, sigma_scale=4.0)
    table = judge(load_profile(), bad)
    row = table.checks[1]
    assert row.verdict == Verdict.FAIL and row.on_fail == OnFail.FAIL
    assert table.passed is False and not table.awaiting_approval
    assert row.reason.startswith("the fit is inconsistent with the noise model: chi2 849 on "
                                 "53 dof (chi2/dof 16, Birge ratio 4), p = 1e-150; sigmas "
                                 "widened 4x")
    soft = profile_with(load_profile(), **{"limits.inconsistent_fit": "approval"})
    table = judge(soft, bad)
    assert table.passed is False and table.awaiting_approval
    assert table.reasons == [table.checks[1].reason]
    approved = judge(soft, bad, approved_by="ada")
    assert approved.passed is True and approved.checks[1].approved_by == "ada"
    assert approved.checks[1].verdict == Verdict.FAIL and approved.reasons == []
    # An approval lifts only what may be approved.
    worse = FitResult(**{**bad.__dict__, "residual_rms_mps2": 1.0})
    assert judge(soft, worse, approved_by="ada").passed is False


def _noise(arw=(0.002, 0.003, 0.0025), gbi=(0.01, 0.02, 0.015), bound=False) -> dict:
    xyz = lambda v: dict(zip("xyz", v, strict=True))  # noqa: E731
    return {"arw_deg_rt_h": xyz(arw), "vrw_mps_rt_h": xyz((0.01, 0.01, 0.01)),
            "gyro_bias_instability_deg_h": xyz(gbi),
            "accel_bias_instability_ug": xyz((5.0, 6.0, 7.0)),
            "gyro_bias_instability_is_bound": bound, "accel_bias_instability_is_bound": False}


def test_noise_limits_judge_the_worst_axis_and_name_it():
    from station.config import NOISE_LIMIT_KEYS
    from station.verdict import NOISE_LIMITS

    assert set(NOISE_LIMITS) == set(NOISE_LIMIT_KEYS)
    profile = profile_with(load_profile(), **{"limits.noise": {
        "arw_max_deg_rt_h": 0.0028, "accel_bias_instability_max_ug": 10.0}})
    table = judge(profile, FitResult(noise=_noise()))
    rows = {c.name: c for c in table.checks}
    arw, abi = rows["noise.arw_deg_rt_h"], rows["noise.accel_bias_instability_ug"]
    assert arw.verdict == Verdict.FAIL and arw.value == 0.003 and arw.limit == 0.0028
    assert arw.reason == ("gyro angle random walk 0.003 deg/rt(h) (axis y) exceeds the limit "
                          "of 0.0028 deg/rt(h)")
    assert abi.verdict == Verdict.PASS and abi.value == 7.0
    assert table.passed is False and table.reasons == [arw.reason]
    # No noise figures at all while a limit asks for them: FAIL, saying so.
    missing = judge(profile, FitResult(noise=None)).checks
    assert all(c.verdict == Verdict.FAIL for c in missing if c.name.startswith("noise."))
    assert "was not measured" in missing[2].reason


def test_a_bias_instability_bound_passes_only_within_the_limit():
    profile = profile_with(load_profile(), **{"limits.noise": {
        "gyro_bias_instability_max_deg_h": 0.018}})
    row = judge(profile, FitResult(noise=_noise(bound=True))).checks[-1]
    assert row.verdict == Verdict.FAIL and "at most 0.02 deg/h" in row.reason
    assert "windows are too short" in row.reason
    row = judge(profile, FitResult(noise=_noise(gbi=(0.01, 0.015, 0.012), bound=True))).checks[-1]
    assert row.verdict == Verdict.PASS


def test_profile_rejects_unknown_noise_limits_and_fit_settings():
    from station.config import ConfigError

    with pytest.raises(ConfigError, match=r"limits\.inconsistent_fit"):
        profile_with(load_profile(), **{"limits.inconsistent_fit": "warn"})
    with pytest.raises(ConfigError, match=r"limits\.noise\.arw_max"):
        profile_with(load_profile(), **{"limits.noise": {"arw_max": 1.0}})
    with pytest.raises(ConfigError, match=r"limits\.noise\.vrw_max_mps_rt_h"):
        profile_with(load_profile(), **{"limits.noise": {"vrw_max_mps_rt_h": -1.0}})
