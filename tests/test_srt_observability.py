"""Any subset of Table 1 (issue 10 item 1): what cannot be separated is decided
structurally, named as combinations, held with its prior carried into the sigma, and
processing and test design agree on it."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics.grades import grade
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.design import NoiseSpec, predicted_sigma
from station.srt.design import TestPlan as Plan
from station.srt.earth import Site
from station.srt.observability import (
    DEFAULT_HELD_PRIOR_DISPLAY,
    OBSERVABILITY_TOL,
    decide,
    nominal_design,
    structural,
)
from station.srt.params import ALL_NAMES, GROUP_OF, PARAM_NAMES, names_for
from station.srt.pipeline import ProcessingOptions, SequenceData, process
from station.srt.sequences import SEQUENCES, TABLE1_ORDER

G = 9.80665
WITHOUT_REVERSED = [k for k in TABLE1_ORDER if "a" not in k]


def _seqs(ids):
    return [SEQUENCES[k] for k in ids]


def test_full_table1_separates_everything_with_and_without_g_sensitivity() -> None:
    for gs in (False, True):
        obs = structural(_seqs(TABLE1_ORDER), G, g_sensitivity=gs)
        assert obs.complete and obs.rank == len(names_for(gs)) and not obs.confounded


def test_without_the_reversed_sequences_only_the_sums_are_seen() -> None:
    obs = structural(_seqs(WITHOUT_REVERSED), G)
    assert obs.held == ("kxxx", "kyyy", "kzzz")
    by = {c.parameter: c for c in obs.confounded}
    assert set(by) == {"kxx", "kyy", "kzz"}
    assert by["kxx"].combination == "kxx + kxxx"
    assert by["kyy"].terms == pytest.approx({"kyy": 1.0, "kyyy": 1.0}, abs=1e-9)
    assert "only kzz + kzzz is seen" in obs.describe()


def test_sequences_1_2_3_see_five_combinations() -> None:
    obs = structural(_seqs(["1", "2", "3"]), G)
    assert obs.rank == 5 and len(obs.held) == 19
    combos = {c.combination for c in obs.confounded}
    assert {"kxx + kxxx", "kyy + kyyy", "kzz + kzzz"} <= combos
    assert any(c.startswith("lzz - lzzz") for c in combos)  # the down of z-down sequences


@pytest.mark.parametrize("gs", [False, True])
def test_the_tolerance_sits_in_a_wide_gap(gs: bool) -> None:
    """Over every single sequence and random subsets, the singular values kept and those
    dropped are many orders apart, so the stated tolerance decides nothing by chance."""
    rng = np.random.default_rng(2)
    subsets = [[k] for k in TABLE1_ORDER]
    subsets += [[k for k in TABLE1_ORDER if rng.random() < 0.5] or ["7"] for _ in range(30)]
    kept, dropped = 1.0, 0.0
    for ids in subsets:
        obs = structural(_seqs(ids), G, g_sensitivity=gs)
        s = obs.singular_values / obs.singular_values[0]
        kept = min(kept, s[obs.rank - 1])
        if obs.rank < s.size:
            dropped = max(dropped, s[obs.rank])
    assert kept > 1e-3 > OBSERVABILITY_TOL > 1e-12 > dropped


def test_held_parameters_are_in_the_span_of_the_free_ones() -> None:
    """The leverage A_f^+ A_h reproduces the held columns: what is held is exactly what the
    free estimates absorb (no part of it reaches the residuals on the nominal design)."""
    for ids in (["1", "2", "3"], WITHOUT_REVERSED, [str(i) for i in range(4, 15)]):
        for gs in (False, True):
            names = names_for(gs)
            a = nominal_design(_seqs(ids), G, gs)
            obs = decide(a, names)
            f = [names.index(n) for n in obs.free]
            h = [names.index(n) for n in obs.held]
            if not h:
                continue
            disp = np.array([GROUP_OF[n].display_scale for n in names])
            ad = a * disp
            np.testing.assert_allclose(ad[:, f] @ (obs.leverage * disp[h] / disp[f][:, None]),
                                       ad[:, h], atol=1e-9 * np.abs(ad).max())


def _noise_free_run(ids, seed: int = 1, **kw):
    rng = np.random.default_rng(seed)
    errors = {n: float(rng.normal(0, 1e-3 * G if n in ("lx", "ly", "lz") else 1e-4))
              for n in PARAM_NAMES}
    cfg = ScenarioConfig(grade="tactical", seed=seed, noise=False, errors=errors,
                         gyro_bias_radps=tuple(np.radians([3.0, -4.0, 5.0]) / 3600),
                         sample_rate_hz=100.0, sequences=tuple(ids))
    rec, truth = simulate_run(cfg)
    data = [SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s,
                         s.rate_dps) for s in rec.sequences]
    return process(data, rec.site, ProcessingOptions(**kw)), truth


SUBSETS = {
    "1,2,3": ["1", "2", "3"],
    "1-3,1a-3a": ["1", "2", "3", "1a", "2a", "3a"],
    "4-14": [str(i) for i in range(4, 15)],
    "single 3": ["3"],
    "single 7": ["7"],
    "single 13": ["13"],
    "random": ["2", "1a", "4", "9", "10", "13"],
    "Table 1 minus 1a": [k for k in TABLE1_ORDER if k != "1a"],
}


@pytest.mark.parametrize("case", sorted(SUBSETS))
def test_any_subset_reports_only_what_it_sees(case: str) -> None:
    """Noise-free, tactical-size errors, 1 mrad fixture: every parameter with a sigma lies
    within max(2, 3 sigma) of the truth, the held ones have none, and the iteration
    converged; nothing absurd."""
    ids = SUBSETS[case]
    res, truth = _noise_free_run(ids)
    assert res.converged, res.stop_reason
    obs = structural(_seqs(ids), G)
    assert res.fixed == obs.held
    for n in PARAM_NAMES:
        scale = GROUP_OF[n].display_scale
        err = (res.errors[n] - truth["errors"][n]) / scale
        s = res.sigma[n]
        if n in res.fixed:
            assert s is None
            # held at the (nominal) input coefficients, to the second order of the update
            assert abs(res.errors[n] / scale) < 1e-3
        else:
            assert abs(err) <= max(2.0, 3.0 * s / scale), f"{n}: {err:.3f} sigma {s / scale:.3f}"
        assert abs(res.errors[n] / scale) < 1e4  # no absurd value (ppm, urad, ug)


def test_process_and_design_name_the_same_held_set_and_combinations() -> None:
    n = grade("tactical").noise
    noise = NoiseSpec(n.arw_rad_per_sqrt_s, n.vrw_mps_per_sqrt_s)
    for ids in (["1", "2", "3"], [str(i) for i in range(4, 15)]):
        res, _ = _noise_free_run(ids)
        plan = Plan(tuple(_seqs(ids)), sample_rate_hz=20.0)
        des = predicted_sigma(plan, noise, Site(45.0, 100.0, 30.0))
        assert des.unobservable == res.fixed
        assert [c.combination for c in des.observability.confounded] == \
            [c.combination for c in res.observability.confounded]
        assert all(des.sigma[h] is None for h in des.unobservable)


def test_a_held_parameter_s_prior_enters_the_sigma_of_what_absorbs_it() -> None:
    """Without 1a-3a only kxx + kxxx is seen: kxx's sigma is its noise sigma and kxxx's
    prior sigma together; a tighter prior (a profile setting) gives a tighter sigma."""
    ids = [k for k in TABLE1_ORDER if k not in ("1a", "2a", "3a")]
    default = DEFAULT_HELD_PRIOR_DISPLAY["gyro_asym"] * 1e-6
    res, truth = _noise_free_run(ids)
    assert res.held_prior_sigma["kxxx"] == pytest.approx(default)
    assert res.sigma["kxx"] == pytest.approx(default, rel=1e-3)
    assert abs(res.errors["kxx"] - truth["errors"]["kxx"] - truth["errors"]["kxxx"]) < 2e-6
    tight, _ = _noise_free_run(ids, held_prior_sigma={"kxxx": 50e-6, "kyyy": 50e-6,
                                                      "kzzz": 50e-6})
    assert tight.sigma["kxx"] == pytest.approx(50e-6, rel=1e-2)
    # A tighter prior cannot widen any sigma (the others see the held ones only through
    # the small part of their effect the fixture errors put outside the free columns).
    assert all(tight.sigma[n] <= res.sigma[n] * 1.001 for n in PARAM_NAMES
               if n not in res.fixed)


def test_g_sensitivity_observability_is_reported() -> None:
    obs = structural(_seqs(["1", "2", "3"]), G, g_sensitivity=True)
    assert set(obs.names) == set(ALL_NAMES)
    assert {"gxx", "gyy", "gzz"} <= set(obs.held)
    assert any("g" in c.held[0] for c in obs.confounded if c.held)
