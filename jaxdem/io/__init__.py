"""Files in and out of a run: trajectories (HDF5 + XDMF for ParaView)."""

from jaxdem.io.trajectory import TrajectoryWriter, read_trajectory, write_xdmf

__all__ = ["TrajectoryWriter", "read_trajectory", "write_xdmf"]
