"""Capture directories: the format's reader and writer live in :mod:`calib.capture` (the file formats'
floor, which every stage imports downward); this module keeps the old import path working."""

from calib.capture import (  # noqa: F401  (re-exported)
    CAPTURE_FORMAT,
    CAPTURE_MAJOR,
    DEFAULT_LASER_COLOUR,
    KINDS,
    LASER_COLOURS,
    PNG_PARAMS,
    ROLES,
    Capture,
    CaptureWriter,
    Frame,
    laser_colour_name,
    read_capture,
)
from calib.fileformat import read_image  # noqa: F401  (re-exported)
