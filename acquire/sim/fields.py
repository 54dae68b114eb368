"""Checked TOML fields: they live in :mod:`calib.tomlfields`; this module keeps the old import path working."""

from calib.tomlfields import Fields, read_toml  # noqa: F401
