"""Reads a corrected sweep exported by freehand as .igs.mha (SimpleITK) and .seq.nrrd (pynrrd)
and checks it against what freehand says it wrote (a JSON file: sizes, spacing, and every
frame's ImageToReferenceTransform, row-major).

usage: read_corrected.py MHA NRRD EXPECTED.json   (exits 1 with a message on a mismatch)"""
import json
import sys

import nrrd
import numpy as np
import SimpleITK as sitk

mha_path, nrrd_path, expected_path = sys.argv[1:4]
expected = json.load(open(expected_path))
w, h, n = expected["dim_size"]


def fail(msg):
    print(msg, file=sys.stderr)
    sys.exit(1)


img = sitk.ReadImage(mha_path)
if img.GetSize() != (w, h, n):
    fail(f"SimpleITK size {img.GetSize()}, expected {(w, h, n)}")
if not np.allclose(img.GetSpacing()[:2], expected["spacing"][:2], rtol=1e-9):
    fail(f"SimpleITK spacing {img.GetSpacing()}, expected {expected['spacing']}")
pixels_mha = sitk.GetArrayFromImage(img)  # (n, h, w)

data, header = nrrd.read(nrrd_path)
# Slicer's layout: x, y, one slice, frames (Fortran order).
pixels_nrrd = np.transpose(data.reshape(w, h, n, order="F") if data.ndim == 4 else data, (2, 1, 0))
if pixels_nrrd.shape != pixels_mha.shape or not np.array_equal(pixels_nrrd, pixels_mha):
    fail(f"pixels differ between the files: {pixels_nrrd.shape} vs {pixels_mha.shape}")

keys = set(img.GetMetaDataKeys())
for k, m in enumerate(expected["image_to_reference"]):
    field = f"Seq_Frame{k:04d}_ImageToReferenceTransform"
    if field not in keys:
        fail(f"{mha_path}: no {field} (SimpleITK keys: {sorted(keys)[:8]}…)")
    from_mha = np.array([float(x) for x in img.GetMetaData(field).split()])
    from_nrrd = np.array([float(x) for x in header[field].split()])
    if not (np.allclose(from_mha, m, atol=1e-6) and np.allclose(from_nrrd, m, atol=1e-6)):
        fail(f"frame {k}: {from_mha} (mha), {from_nrrd} (nrrd), expected {m}")
method = img.GetMetaData("ImageToReferenceMethod") if img.HasMetaDataKey("ImageToReferenceMethod") else None
if method != expected["method"]:
    fail(f"ImageToReferenceMethod {method!r}, expected {expected['method']!r}")
print(f"{n} frames of {w} x {h}: pixels, spacing and {n} ImageToReference transforms agree")
