# roll_node parameters, every one with its default.
#
#   ros2 run npts_roll roll_node --ros-args --params-file config/npts_roll.yaml
#   npts-roll node --params-file config/npts_roll.yaml
#   npts-roll replay BAG --offline --params config/npts_roll.yaml   (the same file, in full)
#   npts-roll fit BAG --params config/npts_roll.yaml
#
# Every key is checked before the node starts: a key it does not declare (a misspelling), a value
# of the wrong type or a file that is not YAML stops it with one line naming the file and the key.
# Keys may be dotted, as here, or nested (conditioning: then sensor_frame: frd). ROS 2 parameters
# are statically typed: an integer is taken for a double (330000 for 330000.0), but a string, a
# bool or a list is not a number, and a fraction is not an integer (psd.* counts samples).
# (ro) marks read-only parameters: they size queues or buffers and are fixed at start-up.
# Everything else can be changed at run time (ros2 param set, or any parameter client); a change
# of model.*, conditioning.*, dt_s or integrator_scheme restarts the model from equilibrium at
# the next sample. Change coupled values (model.r_m with model.h_m) with set_parameters_atomically.
# The key below matches a node named roll_node in the root namespace; for a namespaced node use
# /<namespace>/roll_node: or /**: instead.
roll_node:
  ros__parameters:
    # --- Model (Gibb et al., Table 1 and Sec. 5; SI units, named in each key) --------------------
    model.M_kg: 227.5            # mass of NPTS and stretcher M [kg]
    model.m_kg: 2.55             # mass of the patient m [kg]
    model.r_m: 0.43              # height of the NPTS centre of mass above the floor pivot r [m]
    model.h_m: 0.6               # height of the patient above the floor pivot h [m] (> r_m)
    model.d_m: 0.23              # lateral distance from the centre of mass to each attachment d [m]
    model.Ix_kg_m2: 9.4          # roll moment of inertia about the NPTS centre of mass [kg m^2]
    model.K_n_per_m: 330000.0    # stiffness of each of the two floor attachments K [N/m]
    model.k_n_per_m: 8000.0      # stiffness of the mattress k [N/m]
    model.C_ns_per_m: 1700.0     # damping of each of the two floor attachments C [N s/m]
    model.c_ns_per_m: 60.0       # damping of the mattress c [N s/m]
    model.g_m_s2: 9.81           # gravitational acceleration in the model g [m/s^2]
    patient.mass_kg: 0.0         # this patient's weight [kg], 0.3..10, in place of model.m_kg; 0: not given
    band.k_rel: 2.0              # patient band's prior: mattress k from k/2 to 2k (an assumption)
    band.c_rel: 2.0              # patient band's prior: mattress c from c/2 to 2c (an assumption)
    band.mass_min_kg: 0.5        # patient band's lightest weight when none is given [kg]
    band.mass_max_kg: 5.0        # patient band's heaviest weight when none is given [kg]

    # --- Integrator ---------------------------------------------------------------------------
    dt_s: 0.001                  # largest integration step [s], 1e-6..0.02
    integrator_scheme: rk4       # rk4 | heun | euler

    # --- Floor IMU conditioning (mounting, frames, drift removal, screening) ---------------------
    conditioning.mount_roll_rad: 0.0      # IMU mounting in the vehicle, v = Rz(yaw) Ry(pitch) Rx(roll) v_imu [rad]
    conditioning.mount_pitch_rad: 0.0     # [rad], within +-2 pi
    conditioning.mount_yaw_rad: 0.0       # [rad], within +-2 pi
    conditioning.sensor_frame: flu        # axes the IMU reports in: flu (REP-103) | frd (z down)
    conditioning.highpass_hz: 0.05        # corner of the bias/drift removal [Hz], 0.001..1
    conditioning.use_orientation: false   # take the floor roll from Imu.orientation when provided
    conditioning.level: none              # none | auto: remove a small (<= 10 deg) mounting tilt measured from gravity
    conditioning.level_window_s: 10.0     # live levelling: seconds averaged before the tilt is removed [s], 1..600
    conditioning.sensor_timeout_s: 0.1    # a gap (or backward jump) longer than this restarts the model [s]
    conditioning.accel_saturation_m_s2: 156.9  # |specific force| at or above: sample rejected [m/s^2]
    conditioning.gyro_saturation_rad_s: 34.9   # |angular rate| at or above: sample rejected [rad/s]
    conditioning.g_m_s2: 9.81             # gravity removed from the vertical channel [m/s^2]

    # --- Spectra (rolling Welch; the seed paper's MATLAB pwelch call by default) (ro) -----------
    psd.nperseg: 1000            # segment length [samples]
    psd.noverlap: 500            # samples shared by consecutive segments
    psd.nfft: 1024               # FFT length [samples], >= nperseg; bin spacing is fs/nfft [Hz]
    psd.window: hamming          # scipy.signal.get_window name, or name,arg (kaiser,8)
    psd.symmetric_window: true   # true: MATLAB's symmetric window; false: scipy's periodic one
    psd.detrend: none            # none (MATLAB) | constant (scipy default) | linear
    psd.n_segments: 30           # K, the most recent segments averaged
    psd_rate_hz: 1.0             # rate of psd/* and vibration/patient [Hz], 0.01..50
    imu_rate_hz: 0.0             # (ro) nominal IMU rate for spectra and metrics [Hz]; 0 = estimate from stamps

    # --- ISO 2631-1 exposure (patient vertical Wk, lateral Wd, k = 1) (ro) ----------------------
    iso.exposure_duration_s: 0.0 # daily exposure for the Annex B comparison [s]; 0 = measured duration

    # --- Real time ------------------------------------------------------------------------------
    max_lag_s: 0.5               # drop samples arriving this late beyond the recent best [s]; 0 = never

    # --- Frames ---------------------------------------------------------------------------------
    npts_frame_id: npts          # frame_id of npts/accel and npts/state
    patient_frame_id: patient    # frame_id of patient/accel

    # --- QoS (ro) -------------------------------------------------------------------------------
    imu_qos_reliability: best_effort  # floor/imu: best_effort (sensor data) | reliable (lossless replay)
    imu_qos_depth: 50                 # floor/imu KEEP_LAST depth [messages]
    output_qos_reliability: reliable  # every output: reliable | best_effort
    output_qos_depth: 100             # npts/accel, patient/accel, npts/state KEEP_LAST depth [messages]

    # --- Online estimation (off unless estimation.measure names an IMU topic) (ro) -----------
    estimation.measure: ''  # measured IMU topics: npts/imu, patient/imu (comma separated); empty = off
    estimation.estimate: ''  # parameters corrected; empty = all four (K, C, k, c)
    estimation.prior_rel_sd: 0.3  # prior sd of ln K, ln C, ln k, ln c (0.3 = 30 %)
    estimation.walk_rel_per_sqrt_s: 0.01  # random walk of the log parameters [1/sqrt(s)]
    estimation.accel_noise_m_s2: 0.02  # measured IMUs' accelerometer noise sd per sample [m/s^2]
    estimation.gyro_noise_rad_s: 0.002  # measured IMUs' gyro noise sd per sample [rad/s]
    estimation.floor_accel_noise_m_s2: 0.02  # floor IMU accelerometer noise sd per sample [m/s^2]
    estimation.floor_gyro_noise_rad_s: 0.002  # floor IMU gyro noise sd per sample [rad/s]
    estimation.model_accel_m_s2_per_sqrt_hz: 0.002  # unmodelled acceleration, white [m/s^2/sqrt(Hz)]
    estimation.min_excitation: 3.0  # parameters learn while floor RMS > this x its IMU noise
    estimation.resolved_variance_ratio: 0.025  # resolved: posterior/prior variance below this
    estimation.fit_window_s: 2.0  # window of the fit diagnostic (NIS) [s]
    estimation.fit_tail: 0.001  # tail probability of each chi-square bound
    estimation.stamp_offset_s: 0.0  # measured IMU stamp + this = floor IMU time [s]
    estimation.max_delay_s: 0.05  # floor samples wait at most this for the measured IMUs [s]
    estimation.update_rate_hz: 0.0  # most measurement updates per second and IMU; 0: every sample
    estimation.npts_imu.mount_roll_rad: 0.0  # npts IMU conditioning, as conditioning.mount_roll_rad
    estimation.npts_imu.mount_pitch_rad: 0.0  # npts IMU conditioning, as conditioning.mount_pitch_rad
    estimation.npts_imu.mount_yaw_rad: 0.0  # npts IMU conditioning, as conditioning.mount_yaw_rad
    estimation.npts_imu.sensor_frame: flu  # npts IMU conditioning, as conditioning.sensor_frame
    estimation.npts_imu.highpass_hz: 0.05  # npts IMU conditioning, as conditioning.highpass_hz
    estimation.npts_imu.use_orientation: false  # npts IMU conditioning, as conditioning.use_orientation
    estimation.npts_imu.level: none  # npts IMU conditioning, as conditioning.level
    estimation.npts_imu.level_window_s: 10.0  # npts IMU conditioning, as conditioning.level_window_s
    estimation.npts_imu.sensor_timeout_s: 0.1  # npts IMU conditioning, as conditioning.sensor_timeout_s
    estimation.npts_imu.accel_saturation_m_s2: 156.9  # npts IMU conditioning, as conditioning.accel_saturation_m_s2
    estimation.npts_imu.gyro_saturation_rad_s: 34.9  # npts IMU conditioning, as conditioning.gyro_saturation_rad_s
    estimation.npts_imu.g_m_s2: 9.81  # npts IMU conditioning, as conditioning.g_m_s2
    estimation.patient_imu.mount_roll_rad: 0.0  # patient IMU conditioning, as conditioning.mount_roll_rad
    estimation.patient_imu.mount_pitch_rad: 0.0  # patient IMU conditioning, as conditioning.mount_pitch_rad
    estimation.patient_imu.mount_yaw_rad: 0.0  # patient IMU conditioning, as conditioning.mount_yaw_rad
    estimation.patient_imu.sensor_frame: flu  # patient IMU conditioning, as conditioning.sensor_frame
    estimation.patient_imu.highpass_hz: 0.05  # patient IMU conditioning, as conditioning.highpass_hz
    estimation.patient_imu.use_orientation: false  # patient IMU conditioning, as conditioning.use_orientation
    estimation.patient_imu.level: none  # patient IMU conditioning, as conditioning.level
    estimation.patient_imu.level_window_s: 10.0  # patient IMU conditioning, as conditioning.level_window_s
    estimation.patient_imu.sensor_timeout_s: 0.1  # patient IMU conditioning, as conditioning.sensor_timeout_s
    estimation.patient_imu.accel_saturation_m_s2: 156.9  # patient IMU conditioning, as conditioning.accel_saturation_m_s2
    estimation.patient_imu.gyro_saturation_rad_s: 34.9  # patient IMU conditioning, as conditioning.gyro_saturation_rad_s
    estimation.patient_imu.g_m_s2: 9.81  # patient IMU conditioning, as conditioning.g_m_s2
    # --- Trips (docs/topics.md, "Trips") --------------------------------------------------------
    trip.journal_dir: ""         # (ro) trip journal directory (SQLite); "" = trips in memory only
    trip.end_after_s: 300.0      # a trip ends after this long without an answered sample [s]
    trip.sync_period_s: 5.0      # journal write period [s]: the most a power cut loses
    trip.resume_within_s: 600.0  # (ro) a restart within this long of the last write continues the trip [s]
