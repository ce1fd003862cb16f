"""scanmatch: dense partial correspondence of 3D scans to a template.

Fully Spectral Partial Shape Matching (Litany et al. 2017) with the mesh
processing around it. Modules, one concept each:

- ``mesh``: the ``Mesh`` container, validation, areas, normals, topology
- ``io``: every file format (meshes, maps, ground truth), atomic writes
- ``laplacian``: cotangent / robust Laplacian, eigenbasis, cache
- ``descriptors``: SHOT
- ``solver``: the FSPM MADMM solver on the Stiefel manifold
- ``correspondence``: point-wise map recovery and refinement
- ``evaluation``: geodesic errors (Princeton protocol)
- ``matching``: the end-to-end matcher gluing the above
- ``parallel``: side jobs in a forked child (the matcher's second core)
- ``cli``: the ``scanmatch`` command
"""

__version__ = "0.1.0"
