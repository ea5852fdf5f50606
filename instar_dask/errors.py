"""One small exception hierarchy; every message names the variable, the offending value or
index, what was expected, and the fix."""


class InstarError(Exception):
    """Base class of every error instar_dask raises on purpose."""


class SchemaError(InstarError, ValueError):
    """A flight dataset (or other input) does not match the schema."""


class MissingVariableError(SchemaError, KeyError):
    """A required variable or attribute is absent."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DimensionError(SchemaError):
    """Wrong dimension names or lengths."""


class DtypeError(SchemaError):
    """A variable has the wrong dtype kind."""


class NonFiniteError(SchemaError):
    """NaN or inf where finite numbers are required."""


class TimeOrderError(SchemaError):
    """A time vector is not strictly increasing."""


class TimeGapError(SchemaError):
    """A time vector has a gap larger than the tolerance."""


class NonUniformRateError(SchemaError):
    """The IMU rate is not uniform after nearest-neighbour resampling."""


class UnitsError(SchemaError):
    """Units are missing, not the expected ones, or values are implausible for them."""


class CovarianceError(SchemaError):
    """A covariance matrix is not symmetric or not positive semi-definite."""


class LandingSiteError(SchemaError):
    """Landing-site latitude/longitude/radius out of range."""


class UnknownFormatError(InstarError, ValueError):
    """A file is neither a Zarr store nor a NetCDF file."""


class ConfigError(InstarError, ValueError):
    """A configuration file has unknown keys, wrong types or bad values."""


class DataFileError(InstarError, ValueError):
    """A shipped data file (data/msl, data/aero) is malformed."""


class AeroTableRangeError(InstarError, ValueError):
    """An aerodatabase lookup fell outside the table and the policy is to fail."""
