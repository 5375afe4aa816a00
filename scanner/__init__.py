"""The sensor, real and virtual: calibration, range-image I/O, metric points,
spike removal, the virtual IVC-3D and simulated piles of parts."""

from .calibration import Calibration, CalibrationError
from .io import read_scan, write_scan
from .parts import Part, Symmetry, bundled_bolt, hex_bolt
from .scan import Scan, ScanError
from .spikes import SpikeConfig, remove_spikes

__all__ = ["Calibration", "CalibrationError", "Part", "Scan", "ScanError", "SpikeConfig", "Symmetry",
           "bundled_bolt", "hex_bolt", "read_scan", "remove_spikes", "write_scan"]
