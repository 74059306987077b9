"""Complete depth networks built from :mod:`cvptools.layers`."""

from cvptools.models.cvp import PRECISIONS, CVPConfig, CVPMVSNet, CVPOutput
from cvptools.models.legacy import LegacyOptions

__all__ = ["PRECISIONS", "CVPConfig", "CVPMVSNet", "CVPOutput", "LegacyOptions"]
