"""Exception types of zipmvs_ros. Every check on user or sensor input raises one of these."""


class ZipMVSError(Exception):
    """Base class of every error this package raises on purpose."""


class InputError(ZipMVSError, ValueError):
    """Input data (images, cameras, poses, files) is malformed or inconsistent."""


class ConfigError(ZipMVSError, ValueError):
    """A configuration value or parameter is out of range or inconsistent."""


class CheckpointError(ZipMVSError):
    """A checkpoint cannot be loaded: wrong version, wrong keys or corrupt file."""


class MemoryBudgetError(ZipMVSError):
    """No inference resolution fits the requested memory budget."""


class BagError(ZipMVSError):
    """A rosbag2 bag is missing, truncated, corrupt or lacks the needed topics."""


class DistributedError(ZipMVSError):
    """The Ray cluster cannot be used: Ray is not installed, unreachable, or lost every worker."""
