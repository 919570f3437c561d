"""The EKF core on synthetic data: models against independent derivations, filter behaviour,
back-end agreement, RTS, gating, divergence."""

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from fusionctl.core.filters.ekf import EKFSettings, FilterDivergence, run_ekf, tcp_from_result
from fusionctl.core.filters.ekf_compiled import build_process, frame_kinematics, jerk_blocks, oscillator_blocks
from fusionctl.core.filters.ekf_models import Chain, PinocchioSensors
from fusionctl.core.filters.ekf_synthetic import synthetic_run
from fusionctl.core.kinematics import FRAMES_LOCAL, RobotKinematics
from fusionctl.core.robot import Calibration
from fusionctl.robots import load_robot, load_tool

RNG = np.random.default_rng(7)
COMPLIANCE = np.array([4e-5, 4e-5, 4e-5, 2e-4, 2e-4, 2e-4])   # rad/(N m)


def rmse(e):
    return np.sqrt((e**2).mean(axis=0))


@pytest.fixture(scope="module")
def kin():
    cal = Calibration(robot="ur5e", delta_theta=tuple(RNG.normal(0, 5e-4, 6)), delta_a=tuple(RNG.normal(0, 5e-4, 6)))
    return RobotKinematics(load_robot("ur5e"), cal, load_tool())


@pytest.fixture(scope="module")
def rigid_run(kin):
    return synthetic_run(kin, duration_s=1.0, seed=3)


@pytest.fixture(scope="module")
def elastic_run(kin):
    return synthetic_run(kin, duration_s=1.5, seed=4, compliance=COMPLIANCE, zeta=0.07,
                         imu_bias=(0.02, -0.01, 0.015))


# --- models ------------------------------------------------------------------------------------

def _state():
    return np.r_[RNG.uniform(-2.5, 2.5, 6), RNG.uniform(-1, 1, 6), RNG.uniform(-3, 3, 6)]


def _fd(f, x, h=1e-6):
    return np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(x.size)]).T


@pytest.mark.parametrize("frame", ["imu", "os1", "os2"])
def test_compiled_sensor_kinematics_match_pinocchio_and_finite_differences(kin, frame):
    chain = Chain.from_kinematics(kin)
    Rf, pf = chain.frames[frame]
    for _ in range(3):
        x = _state()
        q, v, a = x[:6], x[6:12], x[12:]
        out = [np.empty(3), np.empty((3, 18)), np.empty(3), np.empty((3, 18))]
        frame_kinematics(q, v, a, chain.Rj, chain.pj, Rf, pf, chain.gravity, *out)
        np.testing.assert_allclose(out[0], kin.velocity(q, v, frame, FRAMES_LOCAL)[:3], atol=1e-14)
        np.testing.assert_allclose(out[2], kin.specific_force(q, v, a, frame), atol=1e-12)

        def vel(x):
            return kin.velocity(x[:6], x[6:12], frame, FRAMES_LOCAL)[:3]

        def force(x):
            return kin.specific_force(x[:6], x[6:12], x[12:], frame)

        np.testing.assert_allclose(out[1], _fd(vel, x), atol=1e-8)
        np.testing.assert_allclose(out[3], _fd(force, x), atol=2e-8)


def test_pinocchio_measurement_jacobians_match_finite_differences(kin):
    sensors = PinocchioSensors(kin, ("os1", "os2"), "imu", optical_sign=-1.0)
    for _ in range(3):
        x = _state()
        h, H = sensors.imu(x)
        np.testing.assert_allclose(h, kin.specific_force(x[:6], x[6:12], x[12:], "imu"), atol=1e-12)
        np.testing.assert_allclose(H, _fd(lambda y: sensors.imu(y)[0], x), atol=2e-8)
        h, H = sensors.optical(x)
        v1 = kin.velocity(x[:6], x[6:12], "os1", FRAMES_LOCAL)[:3]
        np.testing.assert_allclose(h[:2], [-v1[0], v1[2]], atol=1e-14)   # sign on the axis only
        np.testing.assert_allclose(H, _fd(lambda y: sensors.optical(y)[0], x), atol=1e-8)


def test_constant_jerk_discretisation_matches_van_loan():
    """Phi = expm(A dt) and Q = int Phi G G^T Phi^T of the white-jerk model (Van Loan 1978)."""
    A = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]], float)
    G = np.array([[0.0], [0.0], [1.0]])
    for dt in (1e-3, 2.04e-3, 0.01, 0.3):
        T, Qu = jerk_blocks(dt)
        np.testing.assert_allclose(T, expm(A * dt), rtol=1e-14, atol=1e-15)
        vl = expm(np.block([[-A, G @ G.T], [np.zeros((3, 3)), A.T]]) * dt)
        Q_vl = vl[3:, 3:].T @ vl[:3, 3:]
        np.testing.assert_allclose(Qu, Q_vl, rtol=1e-9, atol=1e-20)


def test_oscillator_transition_matches_expm():
    for w2, zeta, dt in ((4e4, 0.07, 2e-3), (1.5e4, 0.0, 1e-2), (9e4, 0.5, 2.04e-3)):
        Ac = np.array([[0.0, 1.0], [-w2, -2 * zeta * np.sqrt(w2)]])
        np.testing.assert_allclose(oscillator_blocks(w2, zeta, dt), expm(Ac * dt), rtol=1e-10, atol=1e-12)


def test_elastic_process_holds_the_quasi_static_deflection():
    """With delta = delta* = -c (n0 + M0 qdd) and delta_d = 0 the spring stays at rest."""
    n = 30
    Phi, b, Q = np.empty((n, n)), np.empty(n), np.empty((n, n))
    n0 = RNG.normal(0, 20, 6)
    M0 = np.diag(RNG.uniform(0.5, 3, 6))
    c = COMPLIANCE
    build_process(2e-3, n, 0, np.full(6, 100.0), np.zeros(6), np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6)),
                  18, n0, M0, np.full(6, 4e4), 0.07, c, np.full(6, 1e-6), -1, 0.0, Phi, b, Q)
    x = np.zeros(n)
    x[12:18] = 0.0
    x[18:24] = -c * n0
    y = Phi @ x + b
    np.testing.assert_allclose(y[18:24], x[18:24], rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(y[24:30], 0.0, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(Q) >= -1e-30)


# --- the filter --------------------------------------------------------------------------------

def _chi2_band(dof: int, n: int, level: float = 0.99) -> tuple[float, float]:
    """Two-sided band of the mean of n NIS values of a consistent filter: chi2(n dof) / n."""
    from scipy.stats import chi2

    a = (1.0 - level) / 2.0
    return chi2.ppf(a, n * dof) / n, chi2.ppf(1.0 - a, n * dof) / n


# measurement dimension of each sensor's update: 6 encoders; one optical sensor (its axis and
# the zero z pseudo-measurement) per update; the IMU's 3-axis specific force
NIS_DOF = {"encoder": 6, "optical": 2, "imu": 3}


def test_each_sensor_mean_nis_is_inside_its_chi_square_band(kin, rigid_run):
    """Consistency per sensor (issue 15 item 7): a wrong R of any sensor moves its mean NIS out
    of the chi2 band, e.g. the optical variance replaced by its std (NIS 1.95 -> 0.014).

    The IMU's innovation covariance is dominated by the predicted acceleration uncertainty,
    i.e. by jerk_psd, not by R_imu (see the elastic test below): the band holds with a
    white-jerk density that suits this smooth synthetic path (60 rad^2/s^5; the default 100
    is conservative here and gives an IMU NIS of ~2.1)."""
    meas, _ = rigid_run
    res = run_ekf(meas, kin, EKFSettings(optical_frames=("os1", "os2"), jerk_psd=(60.0,) * 6))
    for sensor, dof in NIS_DOF.items():
        nis = res.nis[sensor]
        nis = nis[np.isfinite(nis)]
        assert len(nis) == res.updates[sensor] + res.gated[sensor] and len(nis) > 50
        lo, hi = _chi2_band(dof, len(nis))
        assert lo < nis.mean() < hi, (sensor, nis.mean(), (lo, hi))


def test_the_imu_nis_of_the_elastic_filter_measures_its_process_noise_not_r_imu(kin, elastic_run):
    """Why the IMU's mean NIS is ~0.5 on the elastic run: its innovation covariance
    H P H^T + R is almost all H P H^T, the predicted uncertainty of the specific force from the
    white jerk and the joint springs, so the NIS is far below chi2(3) whatever R_imu is (the
    filter is conservative in acceleration: it under-weights the IMU). Not a defect of R."""
    meas, _ = elastic_run
    s = EKFSettings(elastic=True, compliance=tuple(COMPLIANCE), elastic_zeta=0.07, imu_bias=True,
                    optical_frames=("os1", "os2"))
    half_r = dataclasses.replace(s, sigma_imu=tuple(0.5 * np.asarray(s.sigma_imu)))
    lower_q = dataclasses.replace(s, jerk_psd=(30.0,) * 6)
    nis = {k: np.nanmean(run_ekf(meas, kin, v).nis["imu"]) for k, v in
           (("default", s), ("half_r", half_r), ("lower_q", lower_q))}
    lo, _ = _chi2_band(3, int(np.isfinite(run_ekf(meas, kin, s).nis["imu"]).sum()))
    assert nis["default"] < lo                                     # below the band of a consistent filter
    assert nis["half_r"] == pytest.approx(nis["default"], rel=0.05)   # R_imu / 4: the NIS hardly moves
    assert nis["lower_q"] > 1.1 * nis["default"]                   # less process noise: it rises


def test_filter_is_consistent_and_beats_raw_encoder_fk(kin, rigid_run):
    meas, truth = rigid_run
    res = run_ekf(meas, kin, EKFSettings(optical_frames=("os1", "os2")))
    xyz, cov = tcp_from_result(res, kin)
    err = rmse(xyz - truth.tcp)
    fk = rmse(kin.positions(meas.q_encoder, "tool") - truth.tcp)
    assert np.all(err < 0.75 * fk), (err, fk)
    # the encoder innovations are chi2(6)-distributed when the filter is consistent
    nis = res.nis["encoder"]
    assert 4.8 < np.nanmean(nis) < 7.2
    assert np.isfinite(res.nis["imu"]).sum() == res.updates["imu"] + res.gated["imu"]
    # the reported TCP covariance matches the actual error to within a factor of 2
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2)).mean(axis=0)
    assert np.all((0.5 * err < sd) & (sd < 2.0 * err)), (sd, err)
    # Joseph form + symmetrisation: every posterior covariance symmetric positive definite
    P = res.P_link
    assert np.abs(P - np.swapaxes(P, 1, 2)).max() == 0.0
    assert np.linalg.eigvalsh(P).min() > 0.0


@pytest.mark.slow
def test_backends_agree_to_1e9_m(kin, rigid_run, elastic_run):
    cases = [(rigid_run, EKFSettings()), (rigid_run, EKFSettings(smoother="rts", process="dynamics")),
             (elastic_run, EKFSettings(elastic=True, compliance=tuple(COMPLIANCE), imu_bias=True,
                                       smoother="rts"))]
    for (meas, _), s in cases:
        short = dataclasses.replace(meas, t_robot_ns=meas.t_robot_ns[:250], q_encoder=meas.q_encoder[:250],
                                    qd_encoder=meas.qd_encoder[:250], qdd_encoder=meas.qdd_encoder[:250],
                                    tau=meas.tau[:250])
        fast = run_ekf(short, kin, s, "fast")
        ref = run_ekf(short, kin, s, "reference")
        xf, _ = tcp_from_result(fast, kin)
        xr, _ = tcp_from_result(ref, kin)
        assert np.abs(xf - xr).max() < 1e-9
        np.testing.assert_allclose(fast.P_link, ref.P_link, rtol=1e-6, atol=1e-22)
        assert fast.gated == ref.gated and fast.updates == ref.updates


def test_rts_smoother_reduces_error(kin, rigid_run):
    meas, truth = rigid_run
    filt = run_ekf(meas, kin, EKFSettings())
    smooth = run_ekf(meas, kin, EKFSettings(smoother="rts"))
    e_f = rmse(tcp_from_result(filt, kin)[0] - truth.tcp)
    e_s = rmse(tcp_from_result(smooth, kin)[0] - truth.tcp)
    assert np.all(e_s < 0.8 * e_f), (e_s, e_f)
    # smoothing never increases the variance
    assert np.all(np.diagonal(smooth.P_link, axis1=1, axis2=2) <= np.diagonal(filt.P_link, axis1=1, axis2=2) * (1 + 1e-9))


def test_gating_rejects_and_counts_injected_outliers(kin, rigid_run):
    meas, truth = rigid_run
    f = meas.f_imu.copy()
    v = meas.v_optical.copy()
    bad_imu = np.array([10, 35, 60, 85])
    bad_opt = np.array([50, 150, 250, 350, 450])
    f[bad_imu] += np.array([3.0, -2.0, 4.0])            # m/s^2: hundreds of sigma
    v[bad_opt, 0] += 0.5                                  # m/s
    dirty = dataclasses.replace(meas, f_imu=f, v_optical=v)
    res = run_ekf(dirty, kin, EKFSettings())
    clean = run_ekf(meas, kin, EKFSettings())
    assert res.gated["imu"] - clean.gated["imu"] == len(bad_imu)
    assert res.gated["optical"] - clean.gated["optical"] == len(bad_opt)
    e_dirty = rmse(tcp_from_result(res, kin)[0] - truth.tcp)
    e_clean = rmse(tcp_from_result(clean, kin)[0] - truth.tcp)
    np.testing.assert_allclose(e_dirty, e_clean, rtol=0.05)
    # without the gate the same outliers do damage
    open_gate = run_ekf(dirty, kin, EKFSettings(gate_probability=1.0))
    assert open_gate.gated == {"encoder": 0, "optical": 0, "imu": 0}
    assert res.gated["encoder"] == 0   # the encoders are never gated
    assert np.all(rmse(tcp_from_result(open_gate, kin)[0] - truth.tcp) > 1.2 * e_clean)


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_divergence_stops_the_run_with_the_time(kin, rigid_run, backend):
    meas, _ = rigid_run
    with pytest.raises(FilterDivergence) as err:
        run_ekf(meas, kin, EKFSettings(sigma_encoder=(1e-155,) * 6), backend)
    assert err.value.time_s is not None and err.value.time_s >= meas.t_robot_ns[0] * 1e-9
    assert "diverged" in str(err.value)


def test_absurdly_confident_optical_sensors_are_gated_not_trusted(kin, rigid_run):
    meas, truth = rigid_run
    res = run_ekf(meas, kin, EKFSettings(sigma_optical=1e-150, sigma_optical_z=1e-150))
    assert res.gated["optical"] >= 0.75 * (res.gated["optical"] + res.updates["optical"])
    assert np.all(rmse(tcp_from_result(res, kin)[0] - truth.tcp) < 3e-5)


@pytest.mark.parametrize("bad", [dict(sigma_imu=(1e-200,) * 3), dict(sigma0_qd=1e160), dict(jerk_psd=(0.0,) * 6)])
def test_noise_that_is_not_representable_is_refused(kin, rigid_run, bad):
    with pytest.raises(FilterDivergence, match="not positive and finite"):
        run_ekf(rigid_run[0], kin, EKFSettings(**bad))


def test_diverged_when_the_encoders_keep_disagreeing(kin, rigid_run):
    """Encoders that jump 0.05 rad while optical and IMU say the arm moves smoothly."""
    meas, _ = rigid_run
    jumped = dataclasses.replace(meas, q_encoder=meas.q_encoder + np.where(
        (np.arange(meas.q_encoder.shape[0])[:, None] // 5) % 2 == 1, 0.05, 0.0))
    with pytest.raises(FilterDivergence, match="left the chi-square gate") as err:
        run_ekf(jumped, kin, EKFSettings(max_inconsistent_updates=20))
    assert err.value.time_s < meas.t_robot_ns[100] * 1e-9


def test_elastic_model_sees_the_deflection_the_encoders_miss(kin, elastic_run):
    meas, truth = elastic_run
    fk = rmse(kin.positions(meas.q_encoder, "tool") - truth.tcp)
    rigid = rmse(tcp_from_result(run_ekf(meas, kin, EKFSettings()), kin)[0] - truth.tcp)
    s = EKFSettings(elastic=True, compliance=tuple(COMPLIANCE), elastic_zeta=0.07, imu_bias=True)
    res = run_ekf(meas, kin, s)
    elastic = rmse(tcp_from_result(res, kin)[0] - truth.tcp)
    assert fk.max() > 1e-4                      # hundreds of micrometres of sag
    assert np.all(elastic < 0.25 * np.maximum(fk, 4e-5)), (elastic, fk)
    assert np.all(elastic[[0, 2]] < 0.1 * rigid[[0, 2]])
    # the link-side angles are recovered to the encoder noise (2.1-2.5e-5 rad), deflection included
    assert rmse(res.q_link - truth.q_link).max() < 3e-5
    assert rmse(res.q_link - truth.q_link).max() < 0.1 * rmse(truth.q_link - truth.q_motor).max()
    # the static torque balance starts the filter at rest: no transient larger than the noise
    assert np.abs(tcp_from_result(res, kin)[0][:25] - truth.tcp[:25]).max() < 5e-5


def test_joints_without_compliance_stay_rigid(kin, elastic_run):
    """A calibration that identified only the shoulder and elbow (0 = not identified)."""
    meas, truth = elastic_run
    c = (0.0, 4e-5, 4e-5, 0.0, 0.0, 0.0)
    s = EKFSettings(elastic=True, compliance=c, elastic_zeta=0.07, imu_bias=True)
    fast, ref = run_ekf(meas, kin, s, "fast"), run_ekf(meas, kin, s, "reference")
    assert np.abs(tcp_from_result(fast, kin)[0] - tcp_from_result(ref, kin)[0]).max() < 1e-9
    assert np.abs(fast.x[:, [18, 21, 22, 23]]).max() == 0.0          # no deflection on rigid joints
    e = rmse(tcp_from_result(fast, kin)[0] - truth.tcp)
    rigid = rmse(tcp_from_result(run_ekf(meas, kin, EKFSettings()), kin)[0] - truth.tcp)
    assert np.linalg.norm(e) < 0.3 * np.linalg.norm(rigid)


def test_events_outside_the_robot_span_are_dropped(kin, rigid_run):
    meas, _ = rigid_run
    res = run_ekf(meas, kin, EKFSettings())
    inside = ((meas.t_optical_ns >= meas.t_robot_ns[0]) & (meas.t_optical_ns <= meas.t_robot_ns[-1])).sum() + \
        ((meas.t_imu_ns >= meas.t_robot_ns[0]) & (meas.t_imu_ns <= meas.t_robot_ns[-1])).sum()
    assert res.info["events"] == meas.t_robot_ns.size + inside
    assert res.info["dropped_outside_robot_span"] == meas.t_optical_ns.size + meas.t_imu_ns.size - inside
    assert res.t_ns.tolist() == meas.t_robot_ns.tolist()
