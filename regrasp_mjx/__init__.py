"""regrasp_mjx: in-hand re-grasp by gravity-driven sliding, trained on MJX.

Importing the package imports nothing heavy: the MJX environment and the trainers live in their
own modules (``regrasp_mjx.env``, ``regrasp_mjx.ppo`` ...), and ``regrasp_mjx.deploy`` runs on
numpy and OpenCV alone.
"""

__version__ = "0.1.0"
