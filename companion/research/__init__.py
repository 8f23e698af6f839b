"""The paper's study: aligned tables from sessions, training, calibration, evaluation, report.

Offline only: nothing here runs in ``companion run``.
"""
