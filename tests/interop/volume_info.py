"""Independent reader for interop tests: prints a JSON summary of a NRRD / .seg.nrrd (pynrrd)
or NIfTI (nibabel) file: sizes, space, directions, origin, segment metadata and voxel counts
per label value and layer."""
import json
import sys

import numpy as np


def nrrd_info(path):
    import nrrd

    data, h = nrrd.read(path)
    dirs = h.get("space directions")
    out = {
        "sizes": [int(s) for s in h["sizes"]],
        "space": h.get("space"),
        "space_directions": [None if (d is None or (isinstance(d, np.ndarray) and np.isnan(d).all())) else [float(x) for x in d] for d in dirs],
        "space_origin": [float(x) for x in h["space origin"]],
        "segments": [],
        "counts": {},
    }
    i = 0
    while f"Segment{i}_ID" in h:
        out["segments"].append({
            "name": h.get(f"Segment{i}_Name"),
            "label": int(h.get(f"Segment{i}_LabelValue", 1)),
            "layer": int(h.get(f"Segment{i}_Layer", 0)),
        })
        i += 1
    layers = [data] if data.ndim == 3 else [data[l] for l in range(data.shape[0])]
    for li, layer in enumerate(layers):
        vals, counts = np.unique(layer, return_counts=True)
        out["counts"][str(li)] = {str(int(v)): int(c) for v, c in zip(vals, counts) if v != 0}
    return out


def nifti_info(path):
    import nibabel as nib

    img = nib.load(path)
    data = np.asanyarray(img.dataobj)
    vals, counts = np.unique(data, return_counts=True)
    return {
        "shape": [int(s) for s in data.shape],
        "affine_ras": img.affine.tolist(),
        "counts": {str(int(v)): int(c) for v, c in zip(vals, counts) if v != 0},
    }


if __name__ == "__main__":
    p = sys.argv[1]
    info = nifti_info(p) if p.endswith((".nii", ".nii.gz")) else nrrd_info(p)
    print(json.dumps(info))
