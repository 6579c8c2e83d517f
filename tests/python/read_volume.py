"""Reads a volume freehand reconstructed from a sequence file, as .mha (SimpleITK) and .nrrd
(SimpleITK and pynrrd), and checks it against the sequence itself, computed here on its own:
the box of every frame's corner pixels (origin at its minimum corner, the identity direction,
the spacing asked for) and, for a volume made with nearest-voxel interpolation and latest
compounding, that every voxel the last frame reached holds the mean of its pixels there.

usage: read_volume.py SEQUENCE.igs.mha VOLUME.mha VOLUME.nrrd SPACING   (exits 1 on a mismatch)"""
import sys

import nrrd
import numpy as np
import SimpleITK as sitk

seq_path, mha_path, nrrd_path, spacing = sys.argv[1:5]
spacing = float(spacing)


def fail(msg):
    print(msg, file=sys.stderr)
    sys.exit(1)


seq = sitk.ReadImage(seq_path)
w, h, n = seq.GetSize()
frames = sitk.GetArrayFromImage(seq)  # (n, h, w)
transforms = []
for k in range(n):
    key = f"Seq_Frame{k:04d}_ImageToReferenceTransform"
    transforms.append(np.array([float(x) for x in seq.GetMetaData(key).split()]).reshape(4, 4))

corners = np.array([[0, 0, 0, 1], [w - 1, 0, 0, 1], [0, h - 1, 0, 1], [w - 1, h - 1, 0, 1]], float).T
points = np.concatenate([(m @ corners)[:3].T for m in transforms])
lo, hi = points.min(axis=0), points.max(axis=0)
size = tuple(int(np.ceil((hi[a] - lo[a]) / spacing * (1 - 1e-12))) + 1 for a in range(3))

volumes = {}
for path in (mha_path, nrrd_path):
    v = sitk.ReadImage(path)
    if v.GetSize() != size:
        fail(f"{path}: SimpleITK size {v.GetSize()}, the frames' box needs {size}")
    if not np.allclose(v.GetOrigin(), lo, atol=1e-6):
        fail(f"{path}: origin {v.GetOrigin()}, the box's minimum corner is {tuple(lo)}")
    if not np.allclose(v.GetSpacing(), [spacing] * 3, rtol=1e-12):
        fail(f"{path}: spacing {v.GetSpacing()}, expected {spacing}")
    if not np.allclose(v.GetDirection(), np.eye(3).ravel()):
        fail(f"{path}: direction {v.GetDirection()}, expected the identity")
    volumes[path] = sitk.GetArrayFromImage(v)  # (z, y, x)

data, header = nrrd.read(nrrd_path)  # (x, y, z)
if not np.array_equal(np.transpose(data, (2, 1, 0)), volumes[mha_path]):
    fail("pynrrd's voxels differ from SimpleITK's of the .mha")
if not np.array_equal(volumes[nrrd_path], volumes[mha_path]):
    fail("the .nrrd's voxels differ from the .mha's")
if not np.allclose(header["space origin"], lo, atol=1e-6):
    fail(f"pynrrd space origin {header['space origin']}, expected {lo}")

# The last frame, pasted into its nearest voxels: each voxel it reached holds its mean there.
vol = volumes[mha_path].astype(float)
ys, xs = np.mgrid[0:h, 0:w]
pixels = np.stack([xs.ravel(), ys.ravel(), np.zeros(w * h), np.ones(w * h)]).astype(float)
voxel = np.floor(((transforms[-1] @ pixels)[:3].T - lo) / spacing + 0.5).astype(int)
values = frames[-1].ravel().astype(float)
sums, counts = {}, {}
for (i, j, k), value in zip(map(tuple, voxel), values):
    sums[(i, j, k)] = sums.get((i, j, k), 0.0) + value
    counts[(i, j, k)] = counts.get((i, j, k), 0) + 1
worst = 0.0
for (i, j, k), s in sums.items():
    worst = max(worst, abs(vol[k, j, i] - s / counts[(i, j, k)]))
if worst > 0.5 + 1e-6:
    fail(f"a voxel of the last frame differs from its pixels' mean by {worst}")
print(f"{size} voxels at {spacing} mm from {n} frames: box, origin, spacing, direction agree "
      f"(mha, nrrd, pynrrd); the last frame's {len(sums)} voxels within {worst:.3f} of its pixels")
