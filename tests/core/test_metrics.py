"""Error statistics, time association and campaign aggregation against hand computation and evo."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from fusionctl.core import metrics
from fusionctl.core.registration import rigid_fit


def test_table3_statistics_by_hand():
    e = np.array([[1.0, -2.0, 0.0], [3.0, 2.0, 0.0], [-1.0, 0.0, 2.0], [1.0, 4.0, -2.0]]) * 1e-6
    s = metrics.error_statistics(e)
    # x: 1, 3, -1, 1 (um): mean 1, RMSE sqrt(12/4), maxAE 3, Std sqrt((0+4+4+0)/3)
    assert s["x"].mean_m == pytest.approx(1e-6)
    assert s["x"].rmse_m == pytest.approx(np.sqrt(3.0) * 1e-6)
    assert s["x"].maxae_m == pytest.approx(3e-6)
    assert s["x"].std_m == pytest.approx(np.sqrt(8 / 3) * 1e-6)
    # y: -2, 2, 0, 4: mean 1, RMSE sqrt(24/4), maxAE 4, Std sqrt((9+1+1+9)/3)
    assert s["y"].rmse_m == pytest.approx(np.sqrt(6.0) * 1e-6)
    assert s["y"].std_m == pytest.approx(np.sqrt(20 / 3) * 1e-6)
    # 3-D: norms sqrt(5), sqrt(13), sqrt(5), sqrt(21)
    norms = np.sqrt([5.0, 13.0, 5.0, 21.0]) * 1e-6
    assert s["3d"].rmse_m == pytest.approx(np.sqrt(np.mean(norms**2)))
    assert s["3d"].maxae_m == pytest.approx(np.sqrt(21.0) * 1e-6)
    assert s["3d"].mean_m == pytest.approx(norms.mean())
    assert s["3d"].std_m == pytest.approx(np.std(norms, ddof=1))
    assert s["z"].n == 4
    with pytest.raises(ValueError):
        metrics.error_statistics(e[:1])


def test_interpolation_is_linear_not_nearest_and_respects_gaps():
    t = np.arange(0, 1_000_000_000, 2_000_000, dtype=np.int64)        # 500 Hz for 1 s
    v = np.c_[3.0 * t * 1e-9, -t * 1e-9, np.ones(len(t))]
    # remove 50 ms of samples: a gap
    keep = (t < 400_000_000) | (t > 450_000_000)
    tq = np.array([1_000_001, 201_234_567, 425_000_000, 999_000_000, 1_500_000_000], dtype=np.int64)
    out, valid = metrics.interpolate(t[keep], v[keep], tq)
    np.testing.assert_array_equal(valid, [True, True, False, False, False])
    np.testing.assert_allclose(out[:2, 0], 3.0 * tq[:2] * 1e-9, rtol=1e-12)   # exact for a line
    assert np.isnan(out[2]).all()
    # an explicit gap tolerance accepts the hole
    _, valid = metrics.interpolate(t[keep], v[keep], tq, max_gap_s=0.1)
    assert valid[2]


def test_rotation_interpolation_is_slerp():
    t = np.array([0, 10_000_000, 20_000_000], dtype=np.int64)
    r = Rotation.from_rotvec([[0, 0, 0], [0.3, -0.2, 0.1], [0.5, 0.1, -0.4]])
    tq = np.array([2_500_000, 17_000_000], dtype=np.int64)
    out, valid = metrics.interpolate_rotations(t, r.as_matrix(), tq)
    ref = Slerp(t * 1e-9, r)(tq * 1e-9).as_matrix()
    assert valid.all()
    np.testing.assert_allclose(out, ref, atol=1e-12)


def test_association_counts_dropouts_and_overlap():
    t_ref = np.arange(0, 2_000_000_000, 2_040_816, dtype=np.int64)       # 490 Hz for 2 s
    ref = np.c_[t_ref * 1e-9, np.zeros(len(t_ref)), np.zeros(len(t_ref))]
    ref[100:130] = np.nan                                                  # beam lost
    t_est = np.arange(500_000_000, 1_800_000_000, 2_000_000, dtype=np.int64)
    est = np.c_[t_est * 1e-9, np.zeros(len(t_est)), np.zeros(len(t_est))]
    idx, e, a = metrics.associate(t_ref, ref, t_est, est)
    inside = (t_ref >= t_est[0]) & (t_ref <= t_est[-1])
    assert a.n_reference == len(t_ref)
    assert a.n_dropouts == 30
    assert a.n_used == int((inside & np.isfinite(ref[:, 0])).sum())
    assert a.n_outside == int((~inside & np.isfinite(ref[:, 0])).sum())
    assert a.overlap_s == pytest.approx((t_ref[idx[-1]] - t_ref[idx[0]]) * 1e-9)
    np.testing.assert_allclose(e[:, 0], ref[idx, 0], atol=1e-12)           # a line interpolates exactly
    assert a.to_dict()["n_tracker"] == len(t_ref)


def _evo_ape(ref_xyz, est_xyz, t_s, align):
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PoseTrajectory3D

    quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(t_s), 1))
    ref = PoseTrajectory3D(positions_xyz=ref_xyz, orientations_quat_wxyz=quat, timestamps=t_s)
    est = PoseTrajectory3D(positions_xyz=est_xyz, orientations_quat_wxyz=quat, timestamps=t_s)
    if align:
        est.align(ref, correct_scale=False)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_all_statistics()


def test_3d_statistics_agree_with_evo_ape_after_the_same_alignment():
    rng = np.random.default_rng(11)
    n = 3000
    t = np.linspace(0.0, 6.0, n)
    ref = np.c_[0.4 + 0.05 * np.cos(t), 0.1 + 0.05 * np.sin(2 * t), 0.25 + 0.001 * t]
    # an estimate in another frame (rotated and shifted), with noise and a slow bias
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.01, -0.02, 0.3]).as_matrix()
    T[:3, 3] = [0.02, -0.01, 0.005]
    est = (ref + rng.normal(0, 50e-6, ref.shape) + np.c_[20e-6 * np.sin(3 * t), np.zeros(n), np.zeros(n)]) \
        @ T[:3, :3].T + T[:3, 3]
    evo_stats = _evo_ape(ref, est.copy(), t, align=True)
    # the same SE(3) alignment (least squares, no scale), then our statistics
    A = rigid_fit(est, ref)
    aligned = est @ A[:3, :3].T + A[:3, 3]
    ours = metrics.error_statistics(aligned - ref)["3d"]
    assert ours.rmse_m == pytest.approx(evo_stats["rmse"], rel=1e-6)
    assert ours.mean_m == pytest.approx(evo_stats["mean"], rel=1e-6)
    assert ours.maxae_m == pytest.approx(evo_stats["max"], rel=1e-6)
    # evo's std uses N, the paper's (ours) N-1
    assert ours.std_m * np.sqrt((n - 1) / n) == pytest.approx(evo_stats["std"], rel=1e-6)
    # and without alignment, on already registered data
    plain = metrics.error_statistics(est - ref)["3d"]
    assert plain.rmse_m == pytest.approx(_evo_ape(ref, est.copy(), t, align=False)["rmse"], rel=1e-6)


def _doc(rmse_rpd, rmse_ekf, std_rpd=1.0, std_ekf=1.0):
    def axes(r, s):
        return {a: {"rmse_m": r, "maxae_m": 2 * r, "std_m": s, "mean_m": 0.1 * r} for a in metrics.AXES}
    return {"estimators": {"rpd": {"axes": axes(rmse_rpd, std_rpd)}, "ekf": {"axes": axes(rmse_ekf, std_ekf)}}}


def test_campaign_aggregation_averages_repetitions_with_spread_and_improvement():
    docs = [_doc(60e-6, 50e-6), _doc(70e-6, 54e-6), _doc(65e-6, 58e-6)]
    agg = metrics.aggregate_repetitions(docs)
    rmse = agg["ekf"]["axes"]["x"]["rmse_m"]
    assert rmse["mean"] == pytest.approx(54e-6)
    assert rmse["std"] == pytest.approx(4e-6)         # sample std of 50, 54, 58
    assert (rmse["min"], rmse["max"], rmse["n"]) == (pytest.approx(50e-6), pytest.approx(58e-6), 3)
    # improvement over rpd from the repetition means: 100 (65 - 54) / 65
    imp = agg["ekf"]["improvement_over_rpd_percent"]["x"]["rmse_m"]
    assert imp == pytest.approx(100 * (65 - 54) / 65)
    assert agg["rpd"]["improvement_over_rpd_percent"]["3d"]["maxae_m"] == pytest.approx(0.0)
    assert "mean_m" not in agg["ekf"]["improvement_over_rpd_percent"]["x"]
