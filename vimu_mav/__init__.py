"""vimu-mav: a redundant virtual IMU from several BNO055 on a TM4C board, spoken as MAVLink.

Data flows one way: link → decode → per-IMU filter → virtual IMU → navigation → MAVLink out.
See :mod:`vimu_mav.samples` for units, frames and conventions.
"""
__version__ = "0.1.0"
