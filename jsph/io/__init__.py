"""Run output: one HDF5 file per run (`hdf5`: writer, checkpoints, reader; the layout is in its
docstring) and an XDMF file beside it for ParaView (`xdmf`). `load(path)` is re-exported as
`jsph.load`; the names below are the package's face (`io.RunWriter`, `io.load`, ...).
"""
from .hdf5 import (FORMAT, FORMAT_VERSION, STRESS_MEASURE, UNIT_SYSTEM, RunWriter, load,
                   particle_fields, read_checkpoint, restore_model, restore_state, state_paths,
                   write_atomic, write_checkpoint)
from .xdmf import xdmf_text

__all__ = ["FORMAT", "FORMAT_VERSION", "STRESS_MEASURE", "UNIT_SYSTEM", "RunWriter", "load",
           "particle_fields", "read_checkpoint", "restore_model", "restore_state", "state_paths",
           "write_atomic", "write_checkpoint", "xdmf_text"]
