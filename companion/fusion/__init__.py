"""Estimators: frames or trajectories in, positions with honest covariance out.

``protocol`` is the one online-estimator protocol (step with the row and ``dt_s``, fixes at
their time of validity, the estimate with covariance and health), implemented by ``engine``
(the online Algorithm 1 + our options), ``ekf_online`` (the EKF) and ``fixed_lag`` (the GTSAM
fixed-lag smoother); ``select`` builds the configured one; ``delayed`` is the one
time-of-validity lookup they share; ``solution`` the navigation solution every online
estimator's output becomes for the MAVLink side. The blend rule they share with calibration is
:mod:`calib.blend`.
"""
