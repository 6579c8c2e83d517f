"""Writes image stacks as other programs do, for `freehand seq info` to read: SimpleITK
(.mha inline, .mhd + .raw, 8- and 16-bit, RGB) and pynrrd (.nrrd raw and gzip).

usage: write_sequences.py DIR  (prints one line per file: name frames width height element)"""
import sys
from pathlib import Path

import nrrd
import numpy as np
import SimpleITK as sitk

out = Path(sys.argv[1])
w, h, n = 12, 20, 5
stack = (np.arange(n * h * w) % 251).astype(np.uint8).reshape(n, h, w)

img = sitk.GetImageFromArray(stack)  # (z, y, x) → size (x, y, z)
img.SetSpacing((0.3, 0.1, 1.0))
sitk.WriteImage(img, str(out / "sitk.mha"))
sitk.WriteImage(img, str(out / "sitk.mhd"))
img16 = sitk.GetImageFromArray(stack.astype(np.uint16) * 200)
img16.SetSpacing((0.3, 0.1, 1.0))
sitk.WriteImage(img16, str(out / "sitk16.mha"), useCompression=True)

rgb = np.stack([stack, stack // 2, 255 - stack], axis=-1)  # (z, y, x, 3)
img_rgb = sitk.GetImageFromArray(rgb, isVector=True)
img_rgb.SetSpacing((0.3, 0.1, 1.0))
sitk.WriteImage(img_rgb, str(out / "sitk-rgb.mha"))

# pynrrd: axes in file order x, y, frames (Fortran order of the (x, y, z) array).
data = np.transpose(stack, (2, 1, 0))
nrrd.write(str(out / "pynrrd.nrrd"), data, {"encoding": "raw"})
nrrd.write(str(out / "pynrrd-gz.nrrd"), data, {"encoding": "gzip", "kinds": ["domain", "domain", "list"]})
# Colour NRRD: the RGB axis first (fastest), as Slicer writes colour volumes.
rgb_axes = np.transpose(rgb, (3, 2, 1, 0))  # (3, x, y, frames)
nrrd.write(str(out / "pynrrd-rgb.nrrd"), rgb_axes, {"encoding": "gzip", "kinds": ["RGB-color", "domain", "domain", "list"]})
for name in ["sitk.mha", "sitk.mhd", "sitk16.mha", "sitk-rgb.mha", "pynrrd.nrrd", "pynrrd-gz.nrrd", "pynrrd-rgb.nrrd"]:
    print(name)
