"""Estimators: frames or trajectories in, positions with honest covariance out.

``engine`` is the online Algorithm 1 (+ our options) at 20 Hz, ``ekf`` the classical baseline,
``solution`` the navigation solution every online estimator hands to the MAVLink side. The blend
rule they share with calibration is :mod:`calib.blend`.
"""
