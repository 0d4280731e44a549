"""omnipq: semi- and omni-supervised room layout estimation from point clouds.

Walls are quads ``[cx, cy, cz, nx, ny, nz, w, h]`` (metres, z up, horizontal
unit normal). The package is laid out by concern:

- ``omnipq.data``: the scan record, its on-disk format (local or S3), the
  synthetic benchmark, real-data loaders, per-scan preprocessing.
- ``omnipq.geometry``: pure quad and point geometry, equivariant transforms.
- ``omnipq.model``: PointNet++ ops and the PQ-Transformer layout estimator.
- ``omnipq.losses``: the supervised layout loss.
- ``omnipq.semi``: Quad Mean Teacher and Gamma Mixture Filtering math.
- ``omnipq.evaluation``: the layout F1 protocol.
- ``omnipq.training``: the shared train step, the local loop, checkpoints.
- ``omnipq.distributed``: everything that imports Ray or torch.distributed.
"""

__version__ = "0.1.0"
