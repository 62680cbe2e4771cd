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
    xdmf/<dataset>/<k>            frame k of positions, velocities, angular_velocities, quaternions,
                                  beam_damage: HDF5 virtual datasets (no copy) that run.xdmf reads
    steps/<measure>               every step: time, kinetic, beam_energy, broken, group_force, ...
    attrs: scene (the scene file text), status ("complete", "failed: ..." or "interrupted"), bpmjax_version
    checkpoint/                   status "interrupted" only: what continues the run exactly
      state/<leaf>                every leaf of the last State (dtype kept): position, ..., contact/neighbours/pairs,
                                  contact/history, contact/wall_history, wall_position, wall_travel
      extra/<name>                the scene's own record so far (UCS: the curve points)
      attrs                       steps, frames (the frames on the schedule; a last one after them is the
                                  state at the stop), frame_step, wall_seconds, energy_* (the energy check's
                                  sums), neighbours_* (the contact list's layout reached: capacity, cell_capacity,
                                  cell_size, origin, grid, skin, n_particles), inputs (JSON: what a resume must
                                  match), resume (the command that continues it, when a command wrote it)

The file is written as ``run.h5.tmp`` and renamed when closed, so a crash leaves no
half-written ``run.h5``; a run stopped by a detected fault is closed with status
"failed: ..." and keeps every frame written before it; an interrupted one with status
"interrupted" and its checkpoint.  The final state of a run is always its last frame.
A resume (:meth:`RunWriter.reopen`) works on a copy: ``run.h5`` stays as it was until
the resumed run closes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil

import h5py
import numpy as np

from bpmjax import __version__
from bpmjax.core.errors import InputError


class RunWriter:
    """Appends frames of a run to ``DIR/run.h5`` (via a temporary name)."""

    def _bind(self, out_dir, model, group_names, wall_names):
        """The folder, file names, model and names a writer (new or reopened) works with."""
        self.dir = str(out_dir)
        self.path = os.path.join(self.dir, "run.h5")
        self.tmp = self.path + ".tmp"
        self.model = model
        self.group_names = list(group_names)
        self.wall_names = list(wall_names)

    def __init__(self, out_dir, model, scene_text: str = "", group_names=(), wall_names=()):
        os.makedirs(out_dir, exist_ok=True)
        self._bind(out_dir, model, group_names, wall_names)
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
        self.frame_steps = []  # the step of each frame written by this writer
        self.base_frames = 0  # frames kept from the run this one resumes

    FRAME_DATASETS = ("time", "positions", "quaternions", "velocities", "angular_velocities", "beam_broken",
                      "beam_damage", "energy/kinetic", "energy/beam", "energy/contact")

    @classmethod
    def reopen(cls, out_dir, model, group_names=(), wall_names=()):
        """A writer that continues the interrupted ``DIR/run.h5``: a copy (``run.h5.tmp``) keeping its frames
        on the schedule, without its per-step measures and checkpoint (the resumed run writes them again)."""
        self = cls.__new__(cls)
        self._bind(out_dir, model, group_names, wall_names)
        shutil.copyfile(self.path, self.tmp)
        self.f = h5py.File(self.tmp, "r+")
        f = self.f
        keep = int(f["checkpoint"].attrs["frames"])
        for name in self.FRAME_DATASETS:
            f[name].resize(keep, axis=0)
        for name in ("steps", "walls", "checkpoint", "xdmf"):
            if name in f:
                del f[name]
        f.attrs["status"] = "running"
        self.frames = keep
        self.frame_steps = []
        self.base_frames = keep
        return self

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
        self.frame_steps.append(int(np.asarray(state.step)))

    def close(self, measures: dict | None = None, status: str = "complete", extra_attrs: dict | None = None,
              checkpoint=None, inputs: dict | None = None, extra: dict | None = None, resume_command: str | None = None):
        """Store per-step measures, set the status, rename to run.h5 and write run.xdmf.

        ``checkpoint`` (a ``bpmjax.host.runner.Checkpoint``, for status "interrupted"): stored under
        ``checkpoint/`` with ``inputs`` ({name: text}, what a resume must match), ``extra`` ({name:
        array}, the scene's own record) and ``resume_command``."""
        f = self.f
        if checkpoint is not None:
            g = f.create_group("checkpoint")
            for k, v in checkpoint.state_arrays().items():
                g[f"state/{k}"] = v
            for k, v in (extra or {}).items():
                g[f"extra/{k}"] = np.asarray(v)
            for k, v in checkpoint.attributes().items():
                g.attrs[k] = v
            g.attrs["frames"] = self.base_frames + sum(1 for s in self.frame_steps if s <= checkpoint.frame_step)
            g.attrs["inputs"] = json.dumps(inputs or {})
            if resume_command:
                g.attrs["resume"] = resume_command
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
        add_frame_views(f)  # what run.xdmf reads, frame by frame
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


# a folder holding one of these holds a run: a command refuses it without --overwrite (or --resume)
FINISHED_MARKERS = ("run.h5", "summary.json")


def prepare_out_dir(out_dir, *, resume: bool = False, overwrite: bool = False, outputs=()) -> None:
    """Check a command's ``--out`` folder before a run (``InputError``: one line, exit code 2).

    A file is refused; a folder holding a run (``FINISHED_MARKERS``) is refused unless ``overwrite``
    (then ``outputs``, the command's output names, are removed first, so that no old output stays
    beside the new run) or ``resume`` (then it must hold an interrupted run.h5)."""
    out_dir = str(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise InputError(f"--out {out_dir}: is a file, not a folder; name a folder (it is created if missing)")
    run_h5 = os.path.join(out_dir, "run.h5")
    if resume:
        if overwrite:
            raise InputError("--resume and --overwrite exclude each other: --resume continues the run in --out, "
                             "--overwrite starts it again")
        status = _status_or_error(run_h5)
        if status is None:
            left = (" (run.h5.tmp is what a run stopped at once leaves; it holds no checkpoint)"
                    if os.path.exists(run_h5 + ".tmp") else "")
            raise InputError(f"--resume: nothing to resume in {out_dir}: it has no run.h5{left}; run without --resume")
        if status != "interrupted":
            raise InputError(f"--resume: nothing to resume in {out_dir}: its run.h5 has status '{_short(status)}', not "
                             f"'interrupted'; pass --overwrite to run it again, or name another --out")
        return
    present = [n for n in FINISHED_MARKERS if os.path.exists(os.path.join(out_dir, n))]
    if present and not overwrite:
        status = _status_or_error(run_h5)
        if status == "interrupted":
            raise InputError(f"--out {out_dir} holds an interrupted run (run.h5, status 'interrupted'); pass --resume to "
                             f"continue it, or --overwrite to start again")
        what = f"run.h5 with status '{_short(status)}'" if status is not None else ", ".join(present)
        raise InputError(f"--out {out_dir} holds a finished run ({what}); pass --overwrite to replace it, or name "
                         f"another --out")
    if overwrite:
        for name in (*outputs, "run.h5.tmp"):
            path = os.path.join(out_dir, name)
            if os.path.isfile(path):
                os.remove(path)


def _short(text: str, n: int = 80) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _status_or_error(path):
    try:
        return read_status(path)
    except OSError as e:
        raise InputError(f"{path}: cannot be read ({e}); pass --overwrite to replace it") from None


def read_status(path) -> str | None:
    """The status attribute of a run.h5 (None: no such file); raises OSError when it cannot be read."""
    if not os.path.exists(path):
        return None
    with h5py.File(path, "r") as f:
        s = f.attrs.get("status", "")
        return s.decode() if isinstance(s, bytes) else str(s)


def read_checkpoint(path) -> dict:
    """What an interrupted run.h5 keeps to continue: {"state": {leaf: array}, "attrs": {...}, "measures":
    {name: array}, "extra": {name: array}, "inputs": {...}, "frames": int, "status": str}.

    Raises ``KeyError`` when the file has no checkpoint (a finished or failed run)."""
    with h5py.File(path, "r") as f:
        if "checkpoint" not in f:
            raise KeyError("checkpoint")
        g = f["checkpoint"]
        out = {"status": str(f.attrs.get("status", "")), "attrs": dict(g.attrs), "state": {}, "extra": {}, "measures": {}}
        g["state"].visititems(lambda name, obj: out["state"].__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        if "extra" in g:
            g["extra"].visititems(lambda name, obj: out["extra"].__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        if "steps" in f:
            out["measures"] = {k: v[()] for k, v in f["steps"].items() if isinstance(v, h5py.Dataset)}
        out["inputs"] = json.loads(str(g.attrs.get("inputs", "{}")))
        out["frames"] = int(g.attrs["frames"])
        out["scene"] = str(f.attrs.get("scene", ""))
    return out


def differing_inputs(saved: dict, now: dict, derived=("time step",)) -> list:
    """The names of the inputs (``{name: text}``) that differ between an interrupted run and a resume; a
    ``derived`` one (the time step, chosen from the others) is named only when nothing else differs."""
    names = [k for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
    primary = [k for k in names if k not in derived]
    out = []
    for k in primary or names:
        a, b = saved.get(k), now.get(k)
        if k in ("precision", "time step") and a is not None and b is not None:
            out.append(f"{k} ({a} in the run, {b} now)")
        else:
            out.append(k)
    return out


def digest(*arrays) -> str:
    """A short hash of arrays (their bytes, dtypes and shapes): which specimen a run used."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# What run.xdmf shows, {array name in ParaView: (run.h5 dataset, XDMF AttributeType, Center)}; the geometry
# is `positions`, the cells are the beams (`beam_pairs`, lines), or the particles (vertices) in a scene
# without beams. Not shown: `beam_broken` (XDMF has no boolean type, and it is damage >= 0.5: a threshold of
# `damage` shows it) and the per-frame scalars (`time` is each frame's Time; the energies).
XDMF_ARRAYS = {
    "radius": ("radii", "Scalar", "Node"),
    "velocity": ("velocities", "Vector", "Node"),
    "angular_velocity": ("angular_velocities", "Vector", "Node"),
    # w first, body -> lab; "Vector" with 4 components: what both ParaView readers (XDMF Reader, Xdmf3Reader)
    # read as 4 components per point ("Matrix" is one 4N-component tuple to the first)
    "orientation": ("quaternions", "Vector", "Node"),
    "damage": ("beam_damage", "Scalar", "Cell"),
}
# the per-frame datasets run.xdmf reads one frame at a time, through xdmf/<dataset>/<frame>
XDMF_FRAME_DATASETS = ("positions", "velocities", "angular_velocities", "quaternions", "beam_damage")


def add_frame_views(f):
    """``xdmf/<dataset>/<k>`` in an open, writable run.h5: frame k of each of ``XDMF_FRAME_DATASETS`` as an
    HDF5 virtual dataset (no copy: it reads ``<dataset>[k]`` of the same file), replacing any earlier ones.

    run.xdmf names whole datasets only, never a HyperSlab of one: readers that support no HyperSlab (meshio)
    then read every frame, as ParaView does. A zero-width dataset (no beams) gets none."""
    if "xdmf" in f:
        del f["xdmf"]
    frames = f["time"].shape[0]
    for name in XDMF_FRAME_DATASETS:
        d = f[name]
        if 0 in d.shape[1:]:
            continue
        source = h5py.VirtualSource(".", "/" + name, shape=d.shape, dtype=d.dtype)  # ".": this same file
        for k in range(frames):
            layout = h5py.VirtualLayout(shape=d.shape[1:], dtype=d.dtype)
            layout[...] = source[k]
            f.create_virtual_dataset(f"xdmf/{name}/{k}", layout)


def _has_frame_views(f) -> bool:
    frames = f["time"].shape[0]
    return all(0 in f[name].shape[1:] or (f"xdmf/{name}" in f and len(f[f"xdmf/{name}"]) == frames)
               for name in XDMF_FRAME_DATASETS)


def _data_item(f, h5, path) -> str:
    """An XDMF DataItem naming the whole dataset ``path`` of run.h5, with its own shape and number type."""
    d = f[path]
    kind = {"f": "Float", "i": "Int", "u": "UInt"}[d.dtype.kind]
    dims = " ".join(str(s) for s in d.shape)
    return (f'<DataItem Dimensions="{dims}" NumberType="{kind}" Precision="{d.dtype.itemsize}" Format="HDF">'
            f"{h5}:{path}</DataItem>")


def write_xdmf(h5_path: str, xdmf_path: str):
    """An XDMF 3 file that lets ParaView (and meshio) open run.h5 directly: a temporal collection with one
    uniform grid per frame, particles as points, beams as lines (``XDMF_ARRAYS``: what each frame shows).

    Every DataItem names a whole HDF5 dataset: the static ones (``radii``, ``beam_pairs``, ``point_ids``)
    and, for frame k, the views ``xdmf/<dataset>/<k>`` (``add_frame_views``; added here to a run.h5 that
    lacks them). A scene without beams has the particles as vertex cells."""
    with h5py.File(h5_path, "r") as f:
        current = _has_frame_views(f)
    if not current:
        with h5py.File(h5_path, "r+") as f:
            add_frame_views(f)
    h5 = os.path.basename(h5_path)
    grids = []
    with h5py.File(h5_path, "r") as f:
        t = f["time"][()]
        n = f["radii"].shape[0]
        b = f["beam_pairs"].shape[0]
        if b:
            topology = (f'<Topology TopologyType="Polyline" NumberOfElements="{b}" NodesPerElement="2">'
                        f'{_data_item(f, h5, "/beam_pairs")}</Topology>')
        else:
            topology = (f'<Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1">'
                        f'{_data_item(f, h5, "/point_ids")}</Topology>')
        for k, tk in enumerate(t):
            items = [f'<Grid Name="frame{k}" GridType="Uniform">',
                     f'<Time Value="{float(tk)!r}"/>',  # repr: the exact time of run.h5
                     topology,
                     f'<Geometry GeometryType="XYZ">{_data_item(f, h5, f"/xdmf/positions/{k}")}</Geometry>']
            for name, (dataset, kind, center) in XDMF_ARRAYS.items():
                if center == "Cell" and not b:
                    continue  # no beams: no beam arrays
                path = f"/xdmf/{dataset}/{k}" if dataset in XDMF_FRAME_DATASETS else f"/{dataset}"
                items.append(f'<Attribute Name="{name}" AttributeType="{kind}" Center="{center}">'
                             f"{_data_item(f, h5, path)}</Attribute>")
            items.append("</Grid>")
            grids.append("".join(items))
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
