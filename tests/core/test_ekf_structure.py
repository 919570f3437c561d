"""The structure the fast EKF exploits equals the dense formulas it replaces.

The per-joint predict against ``Phi P Phi^T + Q`` of ``build_process``; the expanded Joseph
update against the textbook product form; the elastic link map without A against ``A x + a``
and ``Hl A``; the geometric velocity Jacobian and the force-only sensor jets against the full
forward-mode jets; the
benchmark's arithmetic floor as a filter (its two update forms give the same covariance).
"""

import dataclasses
from fractions import Fraction

import numpy as np
import pytest

from fusionctl.core.filters import ekf_fast
from fusionctl.core.filters.ekf import EKFSettings, prepare, run_ekf, tcp_from_result
from fusionctl.core.filters.ekf_compiled import (
    SENSOR_IMU,
    SENSOR_OPTICAL,
    UNIT_ROUNDOFF,
    _gram_update,
    _joseph,
    _solve_residual_negligible,
    _solve_upper,
    _update,
    build_process,
    chain_frames,
    chain_jets,
    frame_force,
    frame_kinematics,
    frame_outputs,
    frame_velocity,
    link_jacobian,
    link_map,
    link_state,
    predict_jerk,
)
from fusionctl.core.filters.ekf_models import Chain, PinocchioSensors
from fusionctl.core.filters.ekf_synthetic import synthetic_run
from fusionctl.core.kinematics import RobotKinematics
from fusionctl.robots import load_robot, load_tool

RNG = np.random.default_rng(11)
EPS = 1e-15


@pytest.fixture(scope="module")
def kin():
    return RobotKinematics(load_robot("ur5e"), tool=load_tool())


def _spd(n):
    """A covariance with the spread of scales of the filter's state (rad ... rad/s^2, 1e-4 rad)."""
    scale = np.r_[np.full(6, 1e-3), np.full(6, 1e-2), np.full(6, 1e-1), np.full(n - 18, 1e-4)]
    A = RNG.normal(size=(n, n))
    return (A @ A.T / n + np.eye(n)) * np.outer(scale, scale)


def _elastic_args(n, rigid_joint=None):
    c = np.array([4e-5, 4e-5, 4e-5, 2e-4, 2e-4, 2e-4])
    if rigid_joint is not None:
        c[rigid_joint] = 0.0
    M0 = RNG.normal(size=(6, 6))
    return {"n0": RNG.normal(0, 20, 6), "m0": M0 @ M0.T + 2 * np.eye(6), "w2": RNG.uniform(1e4, 9e4, 6), "zeta": 0.07,
            "c": c, "psd": np.full(6, 1e-6)}


@pytest.mark.parametrize("i_delta,i_bias,n", [(-1, -1, 18), (-1, 18, 21), (18, 30, 33), (18, -1, 30)])
@pytest.mark.parametrize("dt", [1e-4, 2.04e-3, 0.05])
def test_per_joint_predict_equals_the_dense_one(i_delta, i_bias, n, dt):
    el = _elastic_args(n, rigid_joint=4)
    psd = RNG.uniform(10, 100, 6)
    Phi, b, Q = np.empty((n, n)), np.empty(n), np.empty((n, n))
    z6, z66 = np.zeros(6), np.zeros((6, 6))
    build_process(dt, n, 0, psd, z6, z66, z66, z66, i_delta, el["n0"], el["m0"], el["w2"], el["zeta"], el["c"],
                  el["psd"], i_bias, 1e-6, Phi, b, Q)
    P = _spd(n)
    x = RNG.normal(size=n) * 0.1
    want_P = Phi @ P @ Phi.T + Q
    want_x = Phi @ x + b
    # rounding scale of each entry: a few eps of the sum of the magnitudes of its terms
    scale_P = np.abs(Phi) @ np.abs(P) @ np.abs(Phi).T + np.abs(Q)
    scale_x = np.abs(Phi) @ np.abs(x) + np.abs(b)
    predict_jerk(x, P, dt, psd, i_delta, el["n0"], el["m0"], el["w2"], el["zeta"], el["c"], el["psd"], i_bias,
                 1e-6, np.empty((3, 3)), np.empty((3, 3)), np.empty((2, 2)), np.empty((6, 2, 4)))
    assert np.all(np.abs(P - want_P) <= 4 * EPS * scale_P + 1e-300)
    assert np.all(np.abs(x - want_x) <= 4 * EPS * scale_x + 1e-300)
    assert np.array_equal(P, P.T)
    if i_delta >= 0:   # the rigid joint's deflection stays decoupled at its token variance
        assert P[i_delta + 4, i_delta + 4] == 1e-24 and np.count_nonzero(P[i_delta + 4]) == 1



@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("dt", [1e-4, 2.04e-3, 0.05])
def test_rigid_block_predict_has_the_bits_of_the_row_and_column_passes(bias, dt):
    """The rigid predict by 3x3 joint blocks does the row/column passes' operations in their
    order: the same bits as the general (elastic) code, here with every joint rigid, whose
    joint and bias entries are those of the rigid model (its deflections decoupled at 0)."""
    el = _elastic_args(33)
    el["c"] = np.zeros(6)
    psd = RNG.uniform(10, 100, 6)
    kept = np.r_[0:18, 30:33] if bias else np.r_[0:18]
    P33 = _spd(33)
    x33 = RNG.normal(size=33) * 0.1
    P, x = P33[np.ix_(kept, kept)].copy(), x33[kept].copy()
    scratch = lambda: (np.empty((3, 3)), np.empty((3, 3)), np.empty((2, 2)), np.empty((6, 2, 4)))
    predict_jerk(x, P, dt, psd, -1, el["n0"], el["m0"], el["w2"], el["zeta"], el["c"], el["psd"],
                 18 if bias else -1, 1e-6, *scratch())
    predict_jerk(x33, P33, dt, psd, 18, el["n0"], el["m0"], el["w2"], el["zeta"], el["c"], el["psd"],
                 30 if bias else -1, 1e-6, *scratch())
    assert np.array_equal(P, P33[np.ix_(kept, kept)])
    assert np.array_equal(x, x33[kept])


def _workspaces(n):
    return (np.empty(n, np.int64), np.empty((6, n)), np.empty((6, 6)), np.empty((6, 6)), np.empty((6, n)),
            np.empty((6, n)), np.empty(6), np.empty(6))


@pytest.mark.parametrize("m,n,encoder", [(6, 18, True), (4, 18, False), (3, 33, False)])
def test_expanded_joseph_update_equals_the_product_form(m, n, encoder):
    P = _spd(n)
    H = np.zeros((m, n))
    if encoder:
        H[:, :6] = np.eye(6)
    else:
        H[:, :12] = RNG.normal(size=(m, 12))
        H[:, n - 3:] = RNG.normal(size=(m, 3))
    R = np.diag(RNG.uniform(1e-8, 1e-6, m))
    x = RNG.normal(size=n) * 0.01
    h = H @ x
    z = h + RNG.normal(size=m) * 1e-3
    S = H @ P @ H.T + R
    K = np.linalg.solve(S, H @ P).T
    G = np.eye(n) - K @ H
    want_P = G @ P @ G.T + K @ R @ K.T
    want_x = x + K @ (z - h)
    want_nis = (z - h) @ np.linalg.solve(S, z - h)
    nis = np.empty(1)
    x_new, P_new = x.copy(), P.copy()
    assert _update(x_new, P_new, H, h, z, R, np.inf, nis, *_workspaces(n), False, encoder) == 1
    np.testing.assert_allclose(nis[0], want_nis, rtol=1e-10)
    np.testing.assert_allclose(x_new, want_x, rtol=1e-10, atol=1e-12 * np.abs(x).max())
    np.testing.assert_allclose(P_new, want_P, rtol=1e-9, atol=1e-9 * np.abs(want_P).max())
    assert np.array_equal(P_new, P_new.T)
    # beyond the gate: nothing applied, the NIS still reported
    x_new, P_new = x.copy(), P.copy()
    assert _update(x_new, P_new, H, h, z, R, 0.5 * want_nis, nis, *_workspaces(n), False, encoder) == 0
    assert np.array_equal(x_new, x) and np.array_equal(P_new, P)
    np.testing.assert_allclose(nis[0], want_nis, rtol=1e-10)


@pytest.mark.parametrize("n", [18, 33])
@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 6])
def test_the_cholesky_joseph_form_equals_the_dense_joseph_for_any_gain(m, n):
    """P - U^T U + E^T E (U = L^-1 HP, E = L^T K^T - U) against (I-KH) P (I-KH)^T + K R K^T.

    For the optimal gain and for a perturbed one (where the E^T E term is what keeps it the
    Joseph form: the short form P - K HP would be wrong by ~1e-2 relative there); symmetric
    to the bit and positive definite; with ``always`` the same to rounding.
    """
    for trial in range(4):
        P = _spd(n)
        H = RNG.normal(size=(m, n)) * RNG.uniform(0.1, 10.0, n)
        R = np.diag(RNG.uniform(1e-8, 1e-6, m)) * np.abs(H @ P @ H.T).max()
        S = H @ P @ H.T + R
        L = np.linalg.cholesky(S)
        HP = H @ P
        U = np.linalg.solve(L, HP)
        K_opt = np.linalg.solve(S, HP).T
        for perturbed in (False, True):
            K = K_opt * (1.0 + 1e-2 * RNG.normal(size=K_opt.shape)) if perturbed else K_opt
            G = np.eye(n) - K @ H
            want = G @ P @ G.T + K @ R @ K.T
            short = P - K @ HP
            got = {}
            for always in (False, True):
                Pn = P.copy()
                Uw, KTw, E = np.zeros((6, n)), np.zeros((6, n)), np.zeros((6, n))
                Uw[:m], KTw[:m] = U, K.T
                applied = _joseph(Pn, m, L, Uw, np.ascontiguousarray(KTw), E, always)
                assert applied == (always or perturbed)
                scale = np.sqrt(np.outer(np.diag(want), np.diag(want)))
                assert np.abs(Pn - want).max() <= 1e-12 * np.abs(want).max()
                assert (np.abs(Pn - want) / scale).max() < 1e-11
                assert np.array_equal(Pn, Pn.T)
                np.linalg.cholesky(Pn)   # positive definite
                got[always] = Pn
            np.testing.assert_allclose(got[False], got[True], rtol=0, atol=1e-14 * np.abs(want).max())
            if perturbed:   # the gain's error is second order in Joseph, first order in the short form
                assert np.abs(short - want).max() > 1e3 * np.abs(got[False] - want).max()


@pytest.mark.parametrize("n", [18, 33])
@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 6])
def test_the_gram_update_gives_the_bits_of_one_row_per_pass(m, n):
    """P - U^T U (+ E^T E) by two rows of U per pass: each entry's products in row order, as
    plain IEEE arithmetic one product at a time (Python floats); mirrored to the bit."""
    P, U, E = _spd(n), RNG.normal(size=(6, n)) * 1e-2, RNG.normal(size=(6, n)) * 1e-9
    for with_e in (False, True):
        want = P.copy()
        for i in range(n):
            for j in range(i + 1):
                v = float(P[i, j])
                for r in range(m):
                    v = v - float(U[r, i]) * float(U[r, j])
                if with_e:
                    for r in range(m):
                        v = v + float(E[r, i]) * float(E[r, j])
                want[i, j] = want[j, i] = v
        got = P.copy()
        _gram_update(got, m, U, E, with_e)
        assert np.array_equal(got, want)


@pytest.mark.parametrize("n", [18, 33])
@pytest.mark.parametrize("m", [1, 3, 4, 6])
def test_the_rounding_bound_proves_the_gain_residual_negligible_as_forming_it_does(m, n):
    """K^T = L^-T U by back substitution: its exact residual E = L^T K^T - U (rational
    arithmetic on the doubles) is within the bound of ``_solve_residual_negligible`` (without
    its factor 2), that bound proves E negligible at the filter's scales, and the Joseph update
    that relies on it (``solved``) gives the bits of the one that forms and measures E. A
    variance the bound cannot cover, or a non-finite gain, makes it form E."""
    for trial in range(3):
        P = _spd(n)
        H = RNG.normal(size=(m, n)) * RNG.uniform(0.1, 10.0, n)
        S = H @ P @ H.T + np.diag(RNG.uniform(1e-8, 1e-6, m)) * np.abs(H @ P @ H.T).max()
        L = np.zeros((6, 6))
        L[:m, :m] = np.linalg.cholesky(S)
        U = np.zeros((6, n))
        U[:m] = np.linalg.solve(L[:m, :m], H @ P)
        KT = U.copy()
        _solve_upper(L, m, KT, n)
        gamma = (m + 1) * UNIT_ROUNDOFF / (1 - (m + 1) * UNIT_ROUNDOFF)
        lf2 = sum(Fraction(v) ** 2 for v in L[:m, :m].ravel())
        for i in range(n):
            e = [sum(Fraction(L[k, r]) * Fraction(KT[k, i]) for k in range(r, m)) - Fraction(U[r, i])
                 for r in range(m)]
            e2 = sum(v * v for v in e)
            assert e2 <= Fraction(gamma) ** 2 * lf2 * sum(Fraction(KT[r, i]) ** 2 for r in range(m))
            assert e2 <= Fraction(1e-20) * Fraction(P[i, i])
        assert _solve_residual_negligible(P, m, L, KT, np.empty(n))
        got = {}
        for solved in (False, True):
            Pn = P.copy()
            assert not _joseph(Pn, m, L, U, KT, np.empty((6, n)), False, solved)
            got[solved] = Pn
        assert np.array_equal(got[True], got[False])
        Pz = P.copy()
        Pz[3, 3] = 0.0                     # a variance no bound on a nonzero gain column covers
        assert not _solve_residual_negligible(Pz, m, L, KT, np.empty(n))
        KTn = KT.copy()
        KTn[0, 5] = np.nan
        assert not _solve_residual_negligible(P, m, L, KTn, np.empty(n))


@pytest.mark.parametrize("n", [18, 33])
def test_the_encoder_update_gives_the_bits_of_the_general_one(n):
    """H = [I 0] through the unit innovation (HP = 0 + P, S = R + P) and through the general code."""
    H = np.zeros((6, n))
    H[:, :6] = np.eye(6)
    R = np.diag(RNG.uniform(1e-10, 1e-8, 6))
    for trial in range(20):
        P = _spd(n)
        if trial % 3 == 0:
            P[2, 5] = P[5, 2] = 0.0        # exact zeros (and their signs) as the filter can have
            P[1, 3] = P[3, 1] = -0.0
        x = RNG.normal(size=n) * 0.01
        h = x[:6].copy()
        z = h + RNG.normal(size=6) * 1e-4
        out = []
        for unit in (False, True):
            xn, Pn, nis = x.copy(), P.copy(), np.empty(1)
            assert _update(xn, Pn, H, h, z, R, np.inf, nis, *_workspaces(n), True, unit) == 1
            out.append((xn.tobytes(), Pn.tobytes(), nis.tobytes()))
        assert out[0] == out[1]
    for bad in (np.nan, np.inf):                 # a non-finite P[:6, :6]: S is refused by both
        P = _spd(n)
        P[0, 4] = P[4, 0] = bad
        for unit in (False, True):
            assert _update(x.copy(), P.copy(), H, h, z, R, np.inf, np.empty(1), *_workspaces(n), True, unit) == -1


def test_link_state_and_jacobian_equal_the_link_map():
    n, i_delta = 33, 18
    el = _elastic_args(n, rigid_joint=1)
    A, a = np.empty((18, n)), np.empty(18)
    link_map(n, i_delta, el["n0"], el["m0"], el["w2"], el["zeta"], el["c"], A, a)
    x = RNG.normal(size=n) * 0.1
    xl = np.empty(18)
    link_state(x, i_delta, el["n0"], el["m0"], el["w2"], el["zeta"], el["c"], xl)
    np.testing.assert_allclose(xl, A @ x + a, rtol=1e-13, atol=1e-13 * np.abs(A @ x + a).max())
    Hl = RNG.normal(size=(6, 18))
    H = np.full((6, n), np.nan)
    link_jacobian(Hl, 3, i_delta, el["m0"], el["w2"], el["zeta"], el["c"], H)
    want = Hl[:3] @ A
    np.testing.assert_allclose(H[:3], want, rtol=1e-13, atol=1e-13 * np.abs(want).max())
    assert np.all(H[:3, [i_delta + 1, i_delta + 7, 30, 31, 32]] == 0.0)   # rigid joint, bias: written as 0


@pytest.mark.parametrize("frame", ["os1", "os2", "imu"])
def test_geometric_velocity_jacobian_and_force_only_jets_equal_the_full_jets(kin, frame):
    chain = Chain.from_kinematics(kin)
    Rf, pf = chain.frames[frame]
    Rf, pf = np.ascontiguousarray(Rf), np.ascontiguousarray(pf)
    for _ in range(3):
        x = np.r_[RNG.uniform(-2.5, 2.5, 6), RNG.uniform(-1, 1, 6), RNG.uniform(-3, 3, 6)]
        full = [np.empty(3), np.empty((3, 18)), np.empty(3), np.empty((3, 18))]
        frame_kinematics(x[:6], x[6:12], x[12:], chain.Rj, chain.pj, Rf, pf, chain.gravity, *full)
        Rw, pw, zw = np.empty((6, 3, 3)), np.empty((6, 3)), np.empty((6, 3))
        chain_frames(x[:6], chain.Rj, chain.pj, Rw, pw, zw)
        v, dv = np.full(3, np.nan), np.full((3, 18), np.nan)
        frame_velocity(x[6:12], Rw, pw, zw, Rf, pf, v, dv, np.empty((6, 3)), np.empty((6, 3)), np.empty((3, 3)))
        np.testing.assert_allclose(v, full[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(dv, full[1], rtol=0, atol=1e-13)
        assert np.all(dv[:, 12:] == 0.0)
        # force only: the skipped (velocity) work leaves the force and its derivatives as they were
        ws = [np.empty((6, 3, 3)), np.empty((6, 3)), np.empty((6, 3)), np.empty((6, 3, 18)), np.empty((6, 3, 18)),
              np.empty((4, 3)), np.empty((4, 3, 18)), np.empty((6, 3)), np.full((6, 3, 18), np.nan)]
        chain_jets(x[:6], x[6:12], x[12:], chain.Rj, chain.pj, *ws)
        out = [np.full(3, np.nan), np.full((3, 18), np.nan), np.full(3, np.nan), np.full((3, 18), np.nan)]
        frame_outputs(ws[0], ws[1], ws[2], ws[4], ws[5], ws[6], Rf, pf, chain.gravity, *out, ws[7], ws[8],
                      False, True)
        assert np.array_equal(out[2], full[2]) and np.array_equal(out[3], full[3])
        assert np.isnan(out[0]).all()   # not computed
        # the analytic specific-force Jacobian (the filter's) against the forward-mode jets
        f, df = np.full(3, np.nan), np.full((3, 18), np.nan)
        frame_force(x[6:12], x[12:], Rw, pw, zw, Rf, pf, chain.gravity, f, df, np.empty((6, 4, 3)),
                    np.empty((16, 3)))
        scale = np.abs(full[3]).max(axis=0, keepdims=True) + 1e-300
        np.testing.assert_allclose(f, full[2], rtol=1e-12, atol=1e-12 * np.abs(full[2]).max())
        assert (np.abs(df - full[3]) / np.maximum(scale, np.abs(full[3]).max() * 1e-6)).max() < 1e-9


def test_fast_rigid_filter_with_imu_bias_agrees_with_the_reference(kin):
    """The bias columns of the IMU Jacobian are set at every event (they used to add up)."""
    meas, _ = synthetic_run(kin, duration_s=0.5, seed=5, imu_bias=(0.02, -0.01, 0.015))
    s = EKFSettings(imu_bias=True)
    fast, ref = run_ekf(meas, kin, s, "fast"), run_ekf(meas, kin, s, "reference")
    assert np.abs(tcp_from_result(fast, kin)[0] - tcp_from_result(ref, kin)[0]).max() < 1e-9
    np.testing.assert_allclose(fast.x[:, 18:21], ref.x[:, 18:21], rtol=0, atol=1e-9)
    assert fast.gated == ref.gated and fast.updates == ref.updates


def test_arithmetic_floor_is_a_filter_whose_two_update_forms_agree(kin):
    meas, _ = synthetic_run(kin, duration_s=0.3, seed=6)
    for s in (EKFSettings(), dataclasses.replace(EKFSettings(), elastic=True, imu_bias=True,
                                                 compliance=(4e-5,) * 3 + (2e-4,) * 3)):
        pb = prepare(meas, kin, s)
        minimal, joseph = ekf_fast.floor_pass(pb, joseph=False), ekf_fast.floor_pass(pb, joseph=True)
        assert np.isfinite(minimal) and minimal > 0.0
        np.testing.assert_allclose(joseph, minimal, rtol=1e-9)



def test_kinematics_floor_evaluates_each_sensor_event_as_pinocchio(kin):
    """The benchmark's kinematics pass sums, per optical event, each sensor's local x velocity
    and the derivative of its z velocity by q_0, per IMU event the x specific force and the
    derivative of its z by q_0, at the event's robot-row state (here the encoder angles and
    random rates): Pinocchio's values summed."""
    meas, _ = synthetic_run(kin, duration_s=0.2, seed=6)
    s = EKFSettings()
    pb = prepare(meas, kin, s)
    N = meas.q_encoder.shape[0]
    states = np.hstack([meas.q_encoder, RNG.normal(0, 0.3, (N, 6)), RNG.normal(0, 1.0, (N, 6))])
    sensors = PinocchioSensors(kin, s.optical_frames, s.imu_frame, optical_sign=1.0)
    want, scale = 0.0, 0.0
    for kind, row in zip(pb.ev_kind, pb.ev_robot, strict=True):
        if kind == SENSOR_OPTICAL:
            h, H = sensors.optical(states[row, :18])
            terms = [*h[0::2], *H[1::2, 0]]
        elif kind == SENSOR_IMU:
            h, H = sensors.imu(states[row, :18])
            terms = [h[0], H[2, 0]]
        else:
            continue
        want += sum(terms)
        scale += sum(abs(t) for t in terms)
    assert (pb.ev_kind != 0).sum() > 100
    got = ekf_fast.kinematics_pass(pb, kin, s, states)
    assert abs(got - want) <= 1e-12 * scale


def test_fast_filter_gives_the_same_bytes_for_the_same_input(kin):
    meas, _ = synthetic_run(kin, duration_s=0.5, seed=4, compliance=(4e-5,) * 3 + (2e-4,) * 3, zeta=0.07,
                            imu_bias=(0.02, -0.01, 0.015))
    s = EKFSettings(elastic=True, imu_bias=True, compliance=(4e-5,) * 3 + (2e-4,) * 3, smoother="rts")
    a, b = run_ekf(meas, kin, s, "fast"), run_ekf(meas, kin, s, "fast")
    for name in ("x", "q_link", "P_link"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert all(np.array_equal(a.nis[k], b.nis[k], equal_nan=True) for k in a.nis)


@pytest.mark.parametrize("elastic", [False, True])
def test_the_loops_link_covariance_has_the_bits_of_the_full_one(kin, elastic):
    """Without RTS the loop keeps P_link itself; it equals the sum numpy forms from the full P."""
    c = (4e-5,) * 3 + (2e-4,) * 3
    if elastic:
        meas, _ = synthetic_run(kin, duration_s=0.5, seed=4, compliance=c, zeta=0.07, imu_bias=(0.02, -0.01, 0.015))
        s = EKFSettings(elastic=True, imu_bias=True, compliance=c)
    else:
        meas, _ = synthetic_run(kin, duration_s=0.5, seed=5, imu_bias=(0.02, -0.01, 0.015))
        s = EKFSettings(imu_bias=True)
    pb = prepare(meas, kin, s)
    lean, full = ekf_fast.run_fast(pb, kin, s, keep_all=False), ekf_fast.run_fast(pb, kin, s, keep_all=True)
    P = full.P_robot
    want = P[:, 0:6, 0:6].copy()
    if elastic:
        want += P[:, 18:24, 18:24] + P[:, 0:6, 18:24] + P[:, 18:24, 0:6]
    assert lean.P_link.tobytes() == want.tobytes() == full.P_link.tobytes()
    assert lean.x_robot.tobytes() == full.x_robot.tobytes()
    assert lean.P_robot is None and lean.x_post is None


def test_events_merge_in_time_then_imu_optical_encoder_then_index():
    """The compiled merge gives lexsort's order of the samples inside the robot span, ties at
    equal times (and repeated robot times) included; the rest is dropped and counted."""
    from fusionctl.core.filters.ekf_problem import Measurements, merge_events

    t_rob = np.arange(0, 100, 10, dtype=np.int64) * 1_000_000
    t_rob[4] = t_rob[3]                                                # a repeated robot time
    t_opt = np.sort(np.r_[RNG.choice(t_rob, 12), -5, 95_000_000, 120_000_000]).astype(np.int64)
    t_imu = np.sort(np.r_[t_rob[::3], t_rob[2], t_opt[1:4], 91_000_000, 200_000_000]).astype(np.int64)
    meas = Measurements(t_robot_ns=t_rob, q_encoder=np.zeros((t_rob.size, 6)), t_optical_ns=t_opt,
                        v_optical=np.zeros((t_opt.size, 2)), t_imu_ns=t_imu, f_imu=np.zeros((t_imu.size, 3)))
    t, kind, idx, robot, dropped = merge_events(meas, EKFSettings())
    inside = [(ts >= t_rob[0]) & (ts <= t_rob[-1]) for ts in (t_rob, t_opt, t_imu)]
    ts = np.r_[t_rob, t_opt[inside[1]], t_imu[inside[2]]]
    ks = np.r_[np.zeros(t_rob.size), np.ones(inside[1].sum()), np.full(inside[2].sum(), 2)].astype(np.int64)
    ix = np.r_[np.arange(t_rob.size), np.nonzero(inside[1])[0], np.nonzero(inside[2])[0]]
    order = np.lexsort((ix, np.array([2, 1, 0])[ks], ts))
    assert np.array_equal(t, ts[order]) and np.array_equal(kind, ks[order]) and np.array_equal(idx, ix[order])
    assert dropped == 5 == t_opt.size + t_imu.size - inside[1].sum() - inside[2].sum()
    assert np.array_equal(robot, np.searchsorted(t_rob, t, side="right") - 1)
    only_robot = merge_events(meas, EKFSettings(use_optical=False, use_imu=False))
    assert np.array_equal(only_robot[0], t_rob) and only_robot[4] == 0


@pytest.mark.parametrize("stream", ["robot", "optical", "imu"])
def test_decreasing_timestamps_name_the_sensor_sample_and_time(stream):
    from fusionctl.core.filters.ekf_problem import Measurements, merge_events
    from fusionctl.errors import DataError

    times = {name: np.arange(0, 50, 5, dtype=np.int64) * 1_000_000 for name in ("robot", "optical", "imu")}
    times[stream][6] = times[stream][4]          # sample 6 earlier than sample 5
    meas = Measurements(t_robot_ns=times["robot"], q_encoder=np.zeros((10, 6)), t_optical_ns=times["optical"],
                        v_optical=np.zeros((10, 2)), t_imu_ns=times["imu"], f_imu=np.zeros((10, 3)))
    name = {"robot": "encoder"}.get(stream, stream)
    with pytest.raises(DataError, match=f"{name} timestamps decrease at sample 6") as err:
        merge_events(meas, EKFSettings())
    assert err.value.time_s == pytest.approx(0.020)


def test_the_nis_summary_is_numpys_columns_counts_and_means():
    """Against the numpy formulas it replaces: the NIS of each sensor at the robot row closing
    its interval (searchsorted left; a later event of a row wins), np.nanmean, the counts."""
    from fusionctl.core.filters.ekf_compiled import nis_summary

    t_rob = np.cumsum(RNG.integers(0, 3, 60)).astype(np.int64) * 1000     # repeated times too
    ev_t = np.sort(RNG.integers(t_rob[0], t_rob[-1] + 1, 400)).astype(np.int64)
    kind = RNG.integers(0, 3, ev_t.size)
    nis = RNG.chisquare(4, ev_t.size)
    nis[RNG.random(ev_t.size) < 0.2] = np.nan
    nis[[7, 99]] = np.inf
    accepted = np.isfinite(nis) & (RNG.random(ev_t.size) < 0.8)
    gate = 6.0
    columns, by_sensor, counts = nis_summary(ev_t, kind, t_rob, nis, accepted, gate)
    row = np.minimum(np.searchsorted(t_rob, ev_t, side="left"), t_rob.size - 1)
    for k in range(3):
        mask = kind == k
        tried = mask & np.isfinite(nis)
        want = np.full(t_rob.size, np.nan)
        want[row[tried]] = nis[tried]
        assert np.array_equal(columns[k], want, equal_nan=True)
        assert counts[k].tolist() == [mask.sum(), (mask & ~np.isnan(nis)).sum(), tried.sum(),
                                      (tried & accepted).sum(), (tried & (nis > gate)).sum() if k == 0 else 0]
        mean = np.add.reduce(by_sensor[k, :counts[k, 0]]) / counts[k, 1]
        assert mean == np.nanmean(nis[mask]) or (np.isinf(mean) and np.isinf(np.nanmean(nis[mask])))


def test_the_chain_is_kept_per_model_object(kin):
    a = ekf_fast.chain_of(kin)
    assert ekf_fast.chain_of(kin) is a
    other = RobotKinematics(load_robot("ur5e"), tool=load_tool())
    b = ekf_fast.chain_of(other)
    assert b is not a and np.array_equal(b.Rj, a.Rj) and sorted(b.frames) == sorted(a.frames)


def test_prepare_hands_out_its_own_copies_of_the_settings_arrays(kin):
    """The settings' arrays are built once per settings; each problem gets copies, and settings
    holding a list (unhashable) are prepared without the cache."""
    meas, _ = synthetic_run(kin, duration_s=0.2, seed=6)
    s = EKFSettings()
    a = prepare(meas, kin, s)
    a.P0[0, 0] = a.R_enc[0, 0] = a.gate[0] = -1.0
    b = prepare(meas, kin, s)
    assert b.P0[0, 0] == s.sigma0_q**2 and b.R_enc[0, 0] == s.sigma_encoder[0] ** 2 and b.gate[0] > 0
    listed = prepare(meas, kin, dataclasses.replace(s, sigma_encoder=list(s.sigma_encoder)))
    assert listed.R_enc.tobytes() == b.R_enc.tobytes()


@pytest.mark.parametrize("n", [18, 33])
def test_an_update_over_structural_columns_gives_the_bits_of_the_nonzero_ones(n):
    """The rigid optical update runs over its structural columns (q, qd) given, not those found
    nonzero in H: a column of zeros among them (or zeros of either sign in P) changes no bit."""
    m = 4
    R = np.diag(RNG.uniform(1e-6, 1e-4, m))
    for trial in range(20):
        H = np.zeros((m, n))
        H[:, :12] = RNG.normal(size=(m, 12))
        H[:, trial % 12] = 0.0                       # a structural column that is all zero here
        if trial % 2:
            H[1, 3] = -0.0
        P = _spd(n)
        P[2, 7] = P[7, 2] = -0.0 if trial % 3 else 0.0
        x = RNG.normal(size=n) * 0.01
        h = H @ x
        z = h + RNG.normal(size=m) * 1e-3
        out = []
        for n_fixed in (0, 12):
            ws = _workspaces(n)
            ws[0][:12] = np.arange(12)
            xn, Pn, nis = x.copy(), P.copy(), np.empty(1)
            assert _update(xn, Pn, H, h, z, R, np.inf, nis, *ws, False, False, n_fixed) == 1
            out.append((xn.tobytes(), Pn.tobytes(), nis.tobytes()))
        assert out[0] == out[1]
