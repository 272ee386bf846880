"""Pieces of the tiny study files the study tests write (tests/test_study.py, tests/test_hostile.py)."""

#: one setting (one target + one CU on three_uav's geometry, exact beamformer, K = 1, 2) and the straight lines
ONE_TARGET_STRAIGHT = """
[[setting]]
name = "one_target"
env = "three_uav"
set = { "beamformer.kind" = "exact" }
fleet.1 = { start_m = [[25.0, 0.0]], end_m = [[25.0, 50.0]] }
fleet.2 = { start_m = [[15.0, 0.0], [35.0, 0.0]], end_m = [[15.0, 50.0], [35.0, 50.0]] }

[[method]]
name = "straight"
kind = "straight_line"
"""
