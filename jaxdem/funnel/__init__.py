"""The fixed-funnel angle-of-repose experiment (ISO 4324): scene, fill, heap measurements, plots.

``geometry`` builds the funnel/plug/pad scene and the initial packing, ``measure``
reads angle of repose, height and bulk density off a simulated heap, ``plots``
draws it. All three are numpy/trimesh/matplotlib only: they take and return
plain arrays, so they work on engine output, on a trajectory file or on a
synthetic heap alike.
"""

from jaxdem.funnel.geometry import FillRegion, FunnelGeometry, from_mesh_file, random_packing

__all__ = ["FillRegion", "FunnelGeometry", "from_mesh_file", "random_packing"]
