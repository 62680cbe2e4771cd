"""``run.h5`` and ``run.xdmf``: the output contract (names are public; scripts depend on them).

run.h5 (SI units; T frames, N particles, B beams)::

    time (T)                      s
    positions (T,N,3)             m
    quaternions (T,N,4)           body -> lab, w first
    velocities (T,N,3)            m/s
    angular_velocities (T,N,3)    rad/s
    beam_broken (T,B)             bool (damage >= 0.5)
    beam_damage (T,B)             0..1
    beam_pairs (B,2)
    radii (N)                     m
    energy/kinetic, energy/beam, energy/contact (T)   J
    steps/<measure>               every step: time, kinetic, beam_energy, broken, group_force, ...
    attrs: scene (the scene file text), status ("complete" or "failed: ..."), bpmjax_version

The file is written as ``run.h5.tmp`` and renamed when closed, so a crash leaves no
half-written ``run.h5``; a run stopped by a detected fault is closed with status
"failed: ..." and keeps every frame written before it.
"""
from __future__ import annotations

import os

import h5py
import numpy as np

from bpmjax import __version__


class RunWriter:
    """Appends frames of a run to ``DIR/run.h5`` (via a temporary name)."""

    def __init__(self, out_dir, model, scene_text: str = "", group_names=(), wall_names=()):
        os.makedirs(out_dir, exist_ok=True)
        self.dir = str(out_dir)
        self.path = os.path.join(self.dir, "run.h5")
        self.tmp = self.path + ".tmp"
        self.model = model
        self.group_names = list(group_names)
        self.wall_names = list(wall_names)
        n, b = model.spec.n_particles, model.spec.n_beams
        self.f = h5py.File(self.tmp, "w")
        f = self.f
        f.attrs["scene"] = scene_text
        f.attrs["bpmjax_version"] = __version__
        f.attrs["status"] = "running"
        f.attrs["units"] = "SI (m, kg, s, N, Pa, J, rad)"
        topo = model.topology
        f["beam_pairs"] = np.stack([np.asarray(topo.beam_i), np.asarray(topo.beam_j)], axis=1).reshape(b, 2)
        f["radii"] = np.asarray(topo.radius)
        f["point_ids"] = np.arange(n, dtype=np.int64)

        def ext(name, shape, dtype=np.float64):
            # chunks must have positive sizes: a scene with no beams (contacts only) has shape (0,)
            chunk = (1,) + tuple(max(1, d) for d in shape) if shape else (256,)
            # a zero-width dataset must be resizable in that axis too (h5py: chunk <= max shape)
            grow = (None,) + tuple(None if d == 0 else d for d in shape)
            f.create_dataset(name, shape=(0,) + shape, maxshape=grow, dtype=dtype, chunks=chunk)

        ext("time", ())
        ext("positions", (n, 3))
        ext("quaternions", (n, 4))
        ext("velocities", (n, 3))
        ext("angular_velocities", (n, 3))
        ext("beam_broken", (b,), bool)
        ext("beam_damage", (b,))
        for k in ("kinetic", "beam", "contact"):
            ext(f"energy/{k}", ())
        self.frames = 0

    def append(self, state, energies: dict):
        """Write one frame. ``energies``: {'kinetic','beam','contact'} in J."""
        f = self.f
        t = self.frames
        for name in ("time", "positions", "quaternions", "velocities", "angular_velocities", "beam_broken", "beam_damage"):
            f[name].resize(t + 1, axis=0)
        for k in ("kinetic", "beam", "contact"):
            f[f"energy/{k}"].resize(t + 1, axis=0)
            f[f"energy/{k}"][t] = float(energies.get(k, 0.0))
        f["time"][t] = float(state.time)
        f["positions"][t] = np.asarray(state.position)
        f["quaternions"][t] = np.asarray(state.quaternion)
        f["velocities"][t] = np.asarray(state.velocity)
        f["angular_velocities"][t] = np.asarray(state.angular_velocity)
        d = np.asarray(state.damage)
        f["beam_damage"][t] = d
        f["beam_broken"][t] = d >= 0.5
        self.frames += 1

    def close(self, measures: dict | None = None, status: str = "complete", extra_attrs: dict | None = None):
        """Store per-step measures, set the status, rename to run.h5 and write run.xdmf."""
        f = self.f
        for k, v in (measures or {}).items():
            f[f"steps/{k}"] = np.asarray(v)
        if self.group_names:
            f["steps"].attrs["group_names"] = self.group_names
        for k, name in enumerate(self.wall_names):
            if measures and "wall_force" in measures:
                f[f"walls/{name}/force"] = np.asarray(measures["wall_force"])[:, k]
                f[f"walls/{name}/position"] = np.asarray(measures["wall_position"])[:, k]
        for k, v in (extra_attrs or {}).items():
            f.attrs[k] = v
        f.attrs["status"] = status
        f.close()
        os.replace(self.tmp, self.path)
        write_xdmf(self.path, os.path.join(self.dir, "run.xdmf"))

    def abort(self):
        """Drop the temporary file (a crash, not a detected fault)."""
        try:
            self.f.close()
        finally:
            if os.path.exists(self.tmp):
                os.remove(self.tmp)


def write_xdmf(h5_path: str, xdmf_path: str):
    """An XDMF 3 file that lets ParaView open run.h5 directly (particles as points, beams as lines)."""
    with h5py.File(h5_path, "r") as f:
        t = f["time"][()]
        n = f["radii"].shape[0]
        b = f["beam_pairs"].shape[0]
    h5 = os.path.basename(h5_path)
    grids = []
    for k, tk in enumerate(t):
        def slab(name, width, dtype="Float", prec=8):
            return (
                f'<DataItem ItemType="HyperSlab" Dimensions="{n} {width}">'
                f'<DataItem Dimensions="3 3" Format="XML">{k} 0 0 1 1 1 1 {n} {width}</DataItem>'
                f'<DataItem Dimensions="{len(t)} {n} {width}" NumberType="{dtype}" Precision="{prec}" Format="HDF">{h5}:/{name}</DataItem>'
                f"</DataItem>"
            )

        beam_attr = (
            f'<DataItem ItemType="HyperSlab" Dimensions="{b}">'
            f'<DataItem Dimensions="3 2" Format="XML">{k} 0 1 1 1 {b}</DataItem>'
            f'<DataItem Dimensions="{len(t)} {b}" NumberType="Float" Precision="8" Format="HDF">{h5}:/beam_damage</DataItem>'
            f"</DataItem>"
        )
        particles = (
            f'<Grid Name="particles" GridType="Uniform">'
            f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1">'
            f'<DataItem Dimensions="{n}" NumberType="Int" Precision="8" Format="HDF">{h5}:/point_ids</DataItem></Topology>'
            f'<Geometry GeometryType="XYZ">{slab("positions", 3)}</Geometry>'
            f'<Attribute Name="radius" AttributeType="Scalar" Center="Node">'
            f'<DataItem Dimensions="{n}" NumberType="Float" Precision="8" Format="HDF">{h5}:/radii</DataItem></Attribute>'
            f'<Attribute Name="velocity" AttributeType="Vector" Center="Node">{slab("velocities", 3)}</Attribute>'
            f"</Grid>"
        )
        beams = ""
        if b:
            beams = (
                f'<Grid Name="beams" GridType="Uniform">'
                f'<Topology TopologyType="Polyline" NumberOfElements="{b}" NodesPerElement="2">'
                f'<DataItem Dimensions="{b} 2" NumberType="Int" Precision="8" Format="HDF">{h5}:/beam_pairs</DataItem></Topology>'
                f'<Geometry GeometryType="XYZ">{slab("positions", 3)}</Geometry>'
                f'<Attribute Name="damage" AttributeType="Scalar" Center="Cell">{beam_attr}</Attribute>'
                f"</Grid>"
            )
        grids.append(
            f'<Grid Name="frame{k}" GridType="Collection" CollectionType="Spatial"><Time Value="{tk:.9g}"/>{particles}{beams}</Grid>'
        )
    text = (
        '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
        '<Grid Name="run" GridType="Collection" CollectionType="Temporal">\n'
        + "\n".join(grids)
        + "\n</Grid></Domain></Xdmf>\n"
    )
    tmp = xdmf_path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, xdmf_path)
