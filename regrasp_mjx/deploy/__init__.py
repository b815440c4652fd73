"""Deployment on a robot's CPU: numpy policy runtime, marker estimator, UDP link, controller.

Imports numpy, OpenCV and (for the simulated robot) mujoco only, never jax: a test checks that
importing this package leaves jax out of ``sys.modules``.
"""
