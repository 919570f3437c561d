"""The physical parameters of the simulator: one typed, documented config per ``[simulate.<section>]``.

Every physical parameter lives in one of the dataclasses below, with its unit, its meaning and
its source (datasheet, the paper, literature, or stated reasoning) in the field metadata, and
the range it may take as the field's constraints (:func:`fusionctl.config.setting`), which
``build_config`` checks naming the key. ``fusionctl/sim`` reads nothing else.
:mod:`fusionctl.sim.spec` parses the ``[simulate]`` table into them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fusionctl.config import setting


def _f(default, unit: str, doc: str, source: str, **constraints):
    """``setting`` with the unit, meaning and source of the default given in that order."""
    return setting(default, unit=unit, doc=doc, source=source, **constraints)


ENCODER_SIDES = ("motor", "output")

TABLE2_ENCODER_RAD = (2.3678e-5, 2.1291e-5, 2.2662e-5, 2.5278e-5, 2.2238e-5, 2.5379e-5)
TABLE2_IMU_M_S2 = (0.0116105, 0.0124071, 0.00990842)
G0 = 9.80665


@dataclass(frozen=True)
class PathConfig:
    """Where and how the controller moves (section ``[simulate.path]``)."""

    centre_m: tuple[float, float, float] = _f(
        (-0.40, -0.05, 0.25), "m", "bounding-box centre of every figure and the working height, base frame",
        "stated choice: a comfortable UR5e workspace (reach 0.85 m), condition number of J about 8")
    tool_rpy_rad: tuple[float, float, float] = _f(
        (math.pi, 0.0, 0.0), "rad", "fixed TCP orientation (roll, pitch, yaw in base): tool z down at the sheet, "
        "tool x along base x, tool y along -base y", "the paper: motion in the base xy-plane, sensors facing the sheet")
    run_in_mm: tuple[float, float] = _f(
        (-30.0, 0.0), "mm", "P0 - P1 in base xy: the run-in route before each figure", "the paper, section 2.2 (length assumed)")
    acceleration_m_s2: float = _f(1.2, "m/s^2", "tangential path acceleration limit",
                                  "UR script manual: moveL default a = 1.2 m/s^2", gt=0.0)
    jerk_m_s3: float = _f(20.0, "m/s^3", "path jerk limit",
                          "stated reasoning: UR does not publish one; 20 m/s^3 ramps the acceleration in 60 ms", gt=0.0)
    standstill_start_s: float = _f(1.0, "s", "standstill recorded before the motion",
                                   "noise identification and clock alignment need standstill and motion", ge=0.0)
    standstill_end_s: float = _f(1.0, "s", "standstill recorded after the motion", "as standstill_start_s", ge=0.0)
    dwell_s: float = _f(0.0, "s", "extra rest at every waypoint (the stop itself is part of the S-curve)",
                        "UR moveL without blend: stop, then go on", ge=0.0)
    calibration_poses: int = _f(30, "", "number of static poses of the calibration path",
                                "typical laser-tracker calibrations use 30-60 poses", gt=0.0)
    calibration_dwell_s: float = _f(0.5, "s", "rest at each calibration pose", "enough to average 245 tracker points", ge=0.0)
    calibration_centre_m: tuple[float, float, float] = _f(
        (-0.40, -0.05, 0.30), "m", "centre of the box the calibration poses fill", "stated choice")
    calibration_half_extent_m: tuple[float, float, float] = _f(
        (0.14, 0.18, 0.10), "m", "half size of that box along base x, y, z", "stated choice: spreads the poses "
        "over the reachable volume around the paper's paths")
    calibration_tilt_max_rad: float = _f(0.40, "rad", "largest tilt of the tool axis from vertical",
                                         "stated: within a 1.5-inch SMR's +/-30 degree acceptance angle", ge=0.0)
    calibration_yaw_max_rad: float = _f(0.6, "rad", "largest turn about the tool axis",
                                        "stated: makes the SMR lever arm observable", ge=0.0)
    joint_speed_rad_s: float = _f(1.05, "rad/s", "joint speed limit of the calibration moves (moveJ)",
                                  "UR moveJ default speed 1.05 rad/s", gt=0.0)
    joint_acceleration_rad_s2: float = _f(1.4, "rad/s^2", "joint acceleration limit (moveJ)",
                                          "UR moveJ default acceleration 1.4 rad/s^2", gt=0.0)
    joint_jerk_rad_s3: float = _f(20.0, "rad/s^3", "joint jerk limit (moveJ)", "stated, as jerk_m_s3", gt=0.0)
    home_q_rad: tuple[float, ...] = _f(
        (-0.2, -1.8, 2.0, -1.8, -1.5708, 1.36), "rad", "joint angles that seed the first IK solution "
        "(elbow up, wrist down)", "stated choice")


@dataclass(frozen=True)
class TruthConfig:
    """How the true robot and sensing unit differ from their descriptions (``[simulate.truth]``)."""

    delta_theta_rad: float = _f(4e-4, "rad", "std of the true joint offsets (per joint)",
                                "DESIGN.md anchor: nominal FK is 1-2 mm off on real UR5e/UR5 recordings", ge=0.0)
    delta_a_m: float = _f(4e-4, "m", "std of the true link-length errors", "as delta_theta_rad", ge=0.0)
    delta_d_m: float = _f(4e-4, "m", "std of the true link-offset errors", "as delta_theta_rad", ge=0.0)
    delta_alpha_rad: float = _f(4e-4, "rad", "std of the true twist errors", "as delta_theta_rad", ge=0.0)
    controller_residual_rad: float = _f(2e-5, "rad", "std of the controller's calibration residual in angles",
                                        "stated: a good but imperfect factory calibration, tens of um at the TCP", ge=0.0)
    controller_residual_m: float = _f(2e-5, "m", "std of the controller's calibration residual in lengths",
                                      "as controller_residual_rad", ge=0.0)
    tcp_m: float = _f(1e-4, "m", "std of the bracket's mounting offset (moves IMU, optics, SMR; the TCP is as defined)",
                      "stated: machined bracket, +/-0.1 mm mounting tolerance", ge=0.0)
    tcp_rad: float = _f(1e-3, "rad", "std of the bracket's mounting rotation about the TCP", "as tcp_m", ge=0.0)
    smr_m: float = _f(1e-4, "m", "std of the true SMR centre vs its description", "as tcp_m", ge=0.0)
    imu_m: float = _f(5e-4, "m", "std of the IMU's true position in the tool", "stated: housing tolerance", ge=0.0)
    imu_rad: float = _f(5e-3, "rad", "std of the IMU's true misalignment",
                        "stated: housing on a bracket, about 0.3 degree", ge=0.0)
    optical_m: float = _f(5e-4, "m", "std of each optical sensor's true position", "as imu_m", ge=0.0)
    optical_rad: float = _f(5e-3, "rad", "std of each optical sensor's axis misalignment", "as imu_rad", ge=0.0)


@dataclass(frozen=True)
class ServoConfig:
    """Motor-side joint servo (``[simulate.servo]``): second order with velocity feed-forward."""

    bandwidth_hz: float = _f(20.0, "Hz", "natural frequency of the position loop",
                             "the issue's guidance (15-30 Hz) for UR joint servos", gt=0.0)
    damping_ratio: float = _f(0.6, "", "damping ratio of the position loop (light underdamping)",
                              "stated: gives lag and a small overshoot at corners", gt=0.0)
    delay_s: float = _f(0.002, "s", "transport delay from target_q to the motor (one 500 Hz cycle)",
                        "stated: the target is applied in the next control cycle", ge=0.0)


@dataclass(frozen=True)
class JointConfig:
    """Elastic joints and drives (``[simulate.joints]``)."""

    stiffness_nm_rad: tuple[float, ...] = _f(
        (2.5e4, 2.5e4, 2.5e4, 5.0e3, 5.0e3, 5.0e3), "N m/rad", "torsional stiffness K per joint",
        "Harmonic Drive CSG catalogue (size 25: 2-4.4e4, size 14-17: 0.3-1.4e4 N m/rad) and Madsen et al. 2020 "
        "(UR flexible-joint identification); gives a first arm mode of about 17 Hz", gt=0.0)
    damping_ratio: float = _f(0.07, "", "modal damping ratio of each joint, D_i = 2 zeta sqrt(K_i M_ii(q0))",
                              "literature on harmonic-drive joints: 0.05-0.1", gt=0.0)
    integration_rate_hz: float = _f(0.0, "Hz", "integration rate of the link dynamics; 0 = automatic "
                                    "(>= 2 kHz and omega_max * h <= 1)", "stability and accuracy of symplectic Euler", ge=0.0)
    torque_constant_nm_a: tuple[float, ...] = _f(
        (13.0, 13.0, 13.0, 9.0, 9.0, 9.0), "N m/A", "joint torque per motor current (after the gear)",
        "ratio target_moment/target_current of a real UR controller log (tests/fixtures/real, 12.6-15.8 N m/A); "
        "wrists assumed smaller", gt=0.0)
    friction_coulomb_nm: tuple[float, ...] = _f((2.0, 2.0, 1.5, 0.6, 0.6, 0.6), "N m",
                                                "Coulomb friction in the currents",
                                                "stated: order of identified UR friction", ge=0.0)
    friction_viscous_nm_s: tuple[float, ...] = _f((3.0, 3.0, 2.0, 0.6, 0.6, 0.6), "N m s/rad",
                                                  "viscous friction in the currents", "as friction_coulomb_nm", ge=0.0)


@dataclass(frozen=True)
class EncoderConfig:
    """Joint encoders and RTDE quantities (``[simulate.encoder]``), 500 Hz."""

    noise_rad: tuple[float, ...] = _f(TABLE2_ENCODER_RAD, "rad", "white noise std of actual_q per joint",
                                      "the paper, Table 2", gt=0.0)
    resolution_bits: int = _f(20, "bit", "encoder counts per revolution = 2^bits",
                              "stated: below the noise (6e-6 rad per count)", ge=0.0)
    velocity_noise_rad_s: float = _f(5e-4, "rad/s", "white noise std of actual_qd",
                                     "stated: velocity from the motor-side encoder before the gear", ge=0.0)
    current_noise_a: float = _f(0.02, "A", "white noise std of actual_current", "stated", ge=0.0)


@dataclass(frozen=True)
class ImuConfig:
    """Xsens MTi-30 (``[simulate.imu]``)."""

    rate_hz: float = _f(100.0, "Hz", "output rate", "the paper, section 2.1", gt=0.0)
    internal_rate_hz: float = _f(2000.0, "Hz", "internal sampling; outputs are means over the interval",
                                 "Xsens MTi 10/100 series: strapdown integration of 2 kHz samples", gt=0.0)
    acc_noise_m_s2: tuple[float, float, float] = _f(TABLE2_IMU_M_S2, "m/s^2", "white noise std per axis at the "
                                                    "output rate", "the paper, Table 2", gt=0.0)
    acc_bias_m_s2: float = _f(2e-3 * G0, "m/s^2", "std of the turn-on accelerometer bias per axis (2 mg)",
                              "the issue: a few mg", ge=0.0)
    acc_bias_instability_m_s2: float = _f(15e-6 * G0, "m/s^2", "in-run bias stability (Gauss-Markov std)",
                                          "MTi-30 datasheet: 15 ug", ge=0.0)
    gyr_noise_rad_s: float = _f(math.radians(0.01) * math.sqrt(50.0), "rad/s",
                                "white noise std of the gyroscope at the output rate",
                                "MTi-30 datasheet: 0.01 deg/s/sqrt(Hz) over a 50 Hz band", ge=0.0)
    gyr_bias_rad_s: float = _f(math.radians(0.2), "rad/s", "std of the turn-on gyroscope bias",
                               "MTi-30 datasheet: bias repeatability 0.2 deg/s", ge=0.0)
    gyr_bias_instability_rad_s: float = _f(math.radians(18.0 / 3600.0), "rad/s", "gyroscope in-run bias stability",
                                           "MTi-30 datasheet: 18 deg/h", ge=0.0)
    bias_correlation_s: float = _f(100.0, "s", "correlation time of the in-run bias (first-order Gauss-Markov)",
                                   "stated", gt=0.0)
    device_id: str = _f("03302D4D", "", "device id in the file name MT_<id>-000.txt", "stated (an MTi-30 style id)")


@dataclass(frozen=True)
class OpticalConfig:
    """Two SICK Speetec 1D on a DAQ (``[simulate.optical]``).

    Error model per sensor: v_meas = v_a (1 + e_scale)(1 - slip - low) + noise, integrated to
    the distance the sensor outputs, where v_a is the sensor's speed over the sheet along its
    axis and v_t the transverse one. ``slip = min(slip_max, c_run * v_t / decorrelation_speed)``:
    transverse motion moves the speckle pattern out of the measuring spot before a Doppler burst
    is complete, so bursts are lost and distance is under-counted (c_run varies per run with the
    surface spot, log-normal). ``low = low_speed_bias * max(0, 1 - |v_a|/rated_speed)``: below the
    rated 0.2 m/s the Doppler frequency is low and the band-pass of the signal processing
    under-reads.
    """

    rate_hz: float = _f(490.0, "Hz", "DAQ sample rate", "the paper, section 2.1", gt=0.0)
    noise_m_s: float = _f(7e-3, "m/s", "white velocity noise std at the sample rate (integrated into distance, "
                          "so that differencing gives Table 2)", "the paper, Table 2", ge=0.0)
    scale_error: float = _f(5e-4, "", "std of the per-run scale error (0.1 % of speed as 2 sigma)",
                            "SICK Speetec 1D datasheet: 0.1 % of speed in 0.2-10 m/s", ge=0.0)
    rated_speed_m_s: float = _f(0.2, "m/s", "lowest speed of the rated accuracy", "SICK Speetec 1D datasheet", gt=0.0)
    low_speed_bias: float = _f(0.02, "", "relative under-reading as the speed goes to 0, falling linearly to 0 at "
                               "the rated speed", "stated assumption (no datasheet figure below the rated range)", ge=0.0)
    decorrelation_speed_m_s: float = _f(0.75, "m/s", "transverse speed at which all bursts would be lost",
                                        "chosen so that the triangle's hypotenuse measured by the sensors is off by "
                                        "about 10 mm (up to 20 mm) at 150 mm/s, as the paper observed (section 4)", gt=0.0)
    decorrelation_spread: float = _f(0.35, "", "log-normal std of the per-run factor c_run",
                                     "stated: the surface under the spot differs between repetitions", ge=0.0)
    slip_max: float = _f(0.9, "", "upper bound of the lost fraction", "stated", gt=0.0)


@dataclass(frozen=True)
class TrackerConfig:
    """Hexagon AT930 laser tracker (``[simulate.tracker]``)."""

    rate_hz: float = _f(490.0, "Hz", "measurement rate", "the paper, section 2.1", gt=0.0)
    noise_m: float = _f(9.3e-6, "m", "white noise std per axis", "the paper / AT930: +/-28 um maximum error "
                        "taken as 3 sigma", ge=0.0)
    distance_m: tuple[float, float] = _f((3.0, 6.0), "m", "range of the horizontal tracker-base distance",
                                         "the issue: tracker several metres away", gt=0.0)
    height_m: tuple[float, float] = _f((-0.3, 0.5), "m", "range of the tracker head height over the base",
                                       "stated: tripod")
    tilt_max_rad: float = _f(5e-3, "rad", "largest tilt of the tracker's vertical axis", "stated: levelled tripod", ge=0.0)
    dropout_rate_hz: float = _f(0.1, "1/s", "rate of beam breaks", "stated: occasional", ge=0.0)
    dropout_mean_s: float = _f(0.02, "s", "mean beam-break duration (exponential)", "stated: short bursts", gt=0.0)


@dataclass(frozen=True)
class ClockConfig:
    """Device clocks (``[simulate.clocks]``): t_ref = t_dev + offset + drift*1e-6*(t_dev - epoch)."""

    offset_max_s: float = _f(2.0, "s", "device offsets are drawn uniformly in +/- this (at most 5)",
                             "the issue: offsets up to seconds", ge=0.0, le=5.0)
    drift_max_ppm: float = _f(50.0, "ppm", "drifts are drawn uniformly in +/- this (at most 100)",
                              "crystal oscillators: tens of ppm", ge=0.0, le=100.0)
    imu_offset_s: float | None = _f(None, "s", "fix the IMU offset instead of drawing it", "for tests", ge=-5.0, le=5.0)
    imu_drift_ppm: float | None = _f(None, "ppm", "fix the IMU drift", "for tests", ge=-100.0, le=100.0)
    optical_offset_s: float | None = _f(None, "s", "fix the optical DAQ offset", "for tests", ge=-5.0, le=5.0)
    optical_drift_ppm: float | None = _f(None, "ppm", "fix the optical DAQ drift", "for tests", ge=-100.0, le=100.0)
    tracker_offset_s: float | None = _f(None, "s", "fix the tracker offset", "for tests", ge=-5.0, le=5.0)
    tracker_drift_ppm: float | None = _f(None, "ppm", "fix the tracker drift", "for tests", ge=-100.0, le=100.0)
    daq_jitter_s: float = _f(2e-6, "s", "white jitter std of the DAQ's time stamps", "stated: us-level", ge=0.0)
    start_skew_max_s: float = _f(0.3, "s", "devices start and stop recording up to this before/after the robot log",
                                 "stated: each device is started by hand or script", ge=0.0)
    controller_start_s: float = _f(0.0, "s", "controller timestamp of the first RTDE row; 0 = drawn in "
                                   "[60, 429000] s (uptime; the IMU's 10 kHz ticks wrap at 429496.7296 s)",
                                   "stated", ge=0.0)


ARCMIN = math.pi / (180.0 * 60.0)


@dataclass(frozen=True)
class HeldOutConfig:
    """Error sources no estimator or calibration of fusionctl models (``[simulate.held_out]``).

    The ``realism`` preset of ``[simulate]`` sets them all: ``"matched"`` turns every one off
    (the world the estimators' models describe, byte-identical to the simulator before these
    existed), ``"held-out"`` turns every one on with the defaults below. Keys set here override
    the preset one by one. docs/simulator.md "Held-out physics" gives the models and sources.
    """

    encoder_side: str = _f("motor", "", "what actual_q reads: 'motor' (before the joint's elasticity, the "
                           "servo's own encoder) or 'output' (after it: link side, transmission error included)",
                           "a switch: report the headline figures under both (issue 15)", choices=ENCODER_SIDES)
    mass_error: float = _f(0.10, "", "relative std of each link mass and the payload mass, truth vs the nominal "
                           "model the controller, calibrate and ekf use",
                           "Kovincic et al. 2019 (UR5 dynamic identification: identified masses 5-20 % off the "
                           "published ones); issue 15: about +/-10 %", ge=0.0)
    com_error_m: float = _f(0.004, "m", "std per axis of each centre of mass (links and payload)",
                            "issue 15: a few mm; CAD-derived UR URDF centres of mass vs identified ones", ge=0.0)
    stiffness_ratio_low: tuple[float, ...] = _f(
        (0.57, 0.57, 0.57, 0.62, 0.62, 0.62), "", "K1/K3 per joint: stiffness below torque_low_nm relative to "
        "[simulate.joints] stiffness (the high-torque K3)",
        "Harmonic Drive CSF catalogue, torsional stiffness: size 25 K1/K2/K3 = 2.5/3.4/4.4e4 N m/rad, size 14 "
        "0.29/0.37/0.47e4 N m/rad (ratio 100)", gt=0.0, le=1.0)
    stiffness_ratio_mid: tuple[float, ...] = _f(
        (0.77, 0.77, 0.77, 0.79, 0.79, 0.79), "", "K2/K3 per joint: stiffness between torque_low_nm and "
        "torque_high_nm", "as stiffness_ratio_low", gt=0.0, le=1.0)
    torque_low_nm: tuple[float, ...] = _f((14.0, 14.0, 14.0, 2.0, 2.0, 2.0), "N m", "T1 per joint: end of the "
                                          "low-stiffness segment", "Harmonic Drive CSF catalogue: T1 = 14 N m "
                                          "(size 25), 2.0 N m (size 14)", gt=0.0)
    torque_high_nm: tuple[float, ...] = _f((48.0, 48.0, 48.0, 6.9, 6.9, 6.9), "N m", "T2 per joint: start of "
                                           "the K3 segment", "Harmonic Drive CSF catalogue: T2 = 48 N m (size 25), "
                                           "6.9 N m (size 14)", gt=0.0)
    hysteresis_rad: float = _f(1.0 * ARCMIN, "rad", "width at zero torque of the torque-deflection loop "
                               "(lost motion): a Dahl friction element in the flexspline, saturating at "
                               "K1 * hysteresis_rad / 2", "Harmonic Drive CSF/CSG catalogue: hysteresis loss "
                               "1 arcmin (ratio >= 80); Tuttle & Seering 1996; Kircanski & Goldenberg 1997", ge=0.0)
    transmission_error_rad: float = _f(0.5 * ARCMIN, "rad", "amplitude of the gear's transmission error at "
                                       "twice the wave-generator (motor) angle",
                                       "Harmonic Drive CSF catalogue: transmission accuracy 1 arcmin peak to peak "
                                       "(size 25); Taghirad & Belanger 1998: dominant at 2x the wave-generator "
                                       "frequency", ge=0.0)
    transmission_error_output_rad: float = _f(0.25 * ARCMIN, "rad", "amplitude of the transmission error once "
                                              "per output revolution (flexspline/circular-spline eccentricity)",
                                              "Taghirad & Belanger 1998; part of the catalogue's 1 arcmin", ge=0.0)
    gear_ratio: float = _f(101.0, "", "harmonic-drive reduction (motor turns per output turn)",
                           "UR e-Series joints: 101:1 harmonic drives (Madsen et al. 2020)", gt=0.0)
    tilt_stiffness_nm_rad: tuple[float, ...] = _f(
        (4.0e5, 4.0e5, 4.0e5, 9.0e4, 9.0e4, 9.0e4), "N m/rad", "moment stiffness of each joint's output bearing "
        "about the axes perpendicular to the joint axis (0 = rigid)",
        "Harmonic Drive CSF-2UH unit catalogue, moment stiffness of the cross-roller bearing: about 4e5 N m/rad "
        "(size 25), 9e4 N m/rad (size 14)", ge=0.0)
    link_bending_ei_nm2: tuple[float, ...] = _f(
        (0.0, 5.4e4, 3.0e4, 0.0, 0.0, 0.0), "N m^2", "bending stiffness E*I of the link after each joint "
        "(0 = rigid): the upper arm and the forearm",
        "aluminium tubes, E = 70 GPa: about 90 x 3 mm (upper arm) and 75 x 3 mm (forearm), estimated from the "
        "UR5e's outer dimensions; stated", ge=0.0)
    temperature_rise_k: float = _f(6.0, "K", "warm-up of the arm over the campaign: T = T0 + rise (1 - "
                                   "exp(-t / warmup_time_s)), t = run index * run_interval_s; the calibration run "
                                   "(first) is the coldest", "Gong, Yuan & Ni 2000 (thermal errors of an industrial "
                                   "robot, 5-10 K joint warm-up); UR joint temperatures in RTDE rise by 5-15 K", ge=0.0)
    warmup_time_s: float = _f(1800.0, "s", "time constant of the warm-up", "Gong, Yuan & Ni 2000: 0.5-1 h", gt=0.0)
    run_interval_s: float = _f(300.0, "s", "time between the starts of consecutive runs of the campaign", "stated", gt=0.0)
    expansion_per_k: float = _f(23e-6, "1/K", "linear thermal expansion of the links (a and d of the DH table)",
                                "aluminium: 23e-6/K", ge=0.0)
    zero_drift_rad_per_k: float = _f(5e-6, "rad/K", "std per joint of the drift of the joint zero with "
                                     "temperature", "Gong, Yuan & Ni 2000 (thermally induced joint-offset errors of "
                                     "a few urad/K); stated", ge=0.0)
    tracker_mpe_constant_m: float = _f(15e-6, "m", "constant part of the tracker's maximum permissible error "
                                       "U_xyz = +/-(a + b r), taken as 2 sigma of the systematic part",
                                       "Hexagon/Leica AT930/AT960 datasheet: MPE +/-(15 um + 6 um/m)", ge=0.0)
    tracker_mpe_ppm: float = _f(6.0, "um/m", "distance-proportional part b of that MPE", "as tracker_mpe_constant_m", ge=0.0)
    smr_centring_m: float = _f(3e-6, "m", "offset of the SMR's optical centre from its sphere centre (seen "
                               "perpendicular to the beam)", "Hexagon/Leica 1.5-inch Red Ring Reflector: centring "
                               "+/-0.0001 in (2.5 um)", ge=0.0)
    imu_scale_error: float = _f(5e-4, "", "std of each axis' scale-factor error (accelerometer and gyroscope)",
                                "Xsens MTi 10-series datasheet: scale-factor / non-linearity 0.03-0.1 % FS", ge=0.0)
    imu_cross_axis_rad: float = _f(math.radians(0.05), "rad", "std of each cross-axis (non-orthogonality) term",
                                   "Xsens MTi 10-series datasheet: alignment error 0.05 deg", ge=0.0)

    def active(self) -> bool:
        """Whether any held-out source is on (a ``matched`` config is not)."""
        return self != MATCHED


MATCHED = HeldOutConfig(
    encoder_side="motor", mass_error=0.0, com_error_m=0.0, stiffness_ratio_low=(1.0,) * 6,
    stiffness_ratio_mid=(1.0,) * 6, hysteresis_rad=0.0, transmission_error_rad=0.0,
    transmission_error_output_rad=0.0, tilt_stiffness_nm_rad=(0.0,) * 6, link_bending_ei_nm2=(0.0,) * 6,
    temperature_rise_k=0.0, zero_drift_rad_per_k=0.0, tracker_mpe_constant_m=0.0, tracker_mpe_ppm=0.0,
    smr_centring_m=0.0, imu_scale_error=0.0, imu_cross_axis_rad=0.0)
REALISM_PRESETS = ("matched", "held-out")


SECTIONS: dict[str, type] = {
    "path": PathConfig, "truth": TruthConfig, "servo": ServoConfig, "joints": JointConfig,
    "encoder": EncoderConfig, "imu": ImuConfig, "optical": OpticalConfig, "tracker": TrackerConfig,
    "clocks": ClockConfig, "held_out": HeldOutConfig,
}
# the number of values of each vector parameter
LENGTHS = {"centre_m": 3, "tool_rpy_rad": 3, "run_in_mm": 2, "calibration_centre_m": 3,
           "calibration_half_extent_m": 3, "home_q_rad": 6, "stiffness_nm_rad": 6, "torque_constant_nm_a": 6,
           "friction_coulomb_nm": 6, "friction_viscous_nm_s": 6, "noise_rad": 6, "acc_noise_m_s2": 3,
           "distance_m": 2, "height_m": 2, "stiffness_ratio_low": 6, "stiffness_ratio_mid": 6,
           "torque_low_nm": 6, "torque_high_nm": 6, "tilt_stiffness_nm_rad": 6, "link_bending_ei_nm2": 6}
