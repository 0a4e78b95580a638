"""E-509 sensor calibration: the one place where volts become nanometres (and back)."""

from ..jit import kernel


@kernel
def volts_to_nm(v, nm_per_v, offset_nm):
    """Sensor monitor voltage to stage position: ``y = offset + v · nm_per_v`` (nm)."""
    return offset_nm + v * nm_per_v


@kernel
def nm_to_volts(y_nm, nm_per_v, offset_nm):
    """Stage position to sensor monitor voltage, the inverse of :func:`volts_to_nm` (V)."""
    return (y_nm - offset_nm) / nm_per_v


def calibration(cfg):
    """``(nm_per_v, offset_nm)`` of a config's ``sensor:`` section, the arguments of both conversions."""
    return cfg.sensor.nm_per_v, cfg.sensor.offset_nm
