"""``usnav register slice`` loads no SciPy, whose import costs its start ~0.2 s (issue 21)."""

import json
import subprocess
import sys
import textwrap

import numpy as np
import SimpleITK as sitk

from fusion.phantoms.slice_pairs import make_synthetic_pair


def test_register_slice_command_imports_no_scipy(tmp_path):
    pair = make_synthetic_pair(3, shape=(40, 40, 40), image_shape=(36, 48))
    sitk.WriteImage(pair.us3d, str(tmp_path / "us3d.nrrd"))
    image = sitk.GetImageFromArray(pair.us2d)
    image.SetSpacing(pair.spacing)
    sitk.WriteImage(image, str(tmp_path / "us2d.mha"))
    sitk.WriteImage(sitk.GetImageFromArray(pair.fan.astype(np.uint8)), str(tmp_path / "fan.mha"))
    init = ",".join(f"{v:.6f}" for v in pair.params + np.array([0.02, 0.0, 0.0, 1.0, 0.0, 0.0]))
    out = tmp_path / "r.json"
    code = textwrap.dedent(f"""
        import sys
        from planning.cli import main

        code = main(["register", "slice", "--us3d", {str(tmp_path / "us3d.nrrd")!r},
                     "--us2d", {str(tmp_path / "us2d.mha")!r}, "--init={init}",
                     "--fan-mask", {str(tmp_path / "fan.mha")!r}, "--max-motion", "0.1,3",
                     "--preset", "fast", "--device", "cpu", "--threads", "1", "--no-cache",
                     "--out", {str(out)!r}])
        print(code, sorted(m for m in sys.modules if m.split(".")[0] == "scipy"),
              file=sys.stderr)
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         encoding="utf-8", timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stderr.strip().splitlines()[-1] == "0 []", run.stderr
    result = json.loads(out.read_text(encoding="utf-8"))
    # it registered: from 0.02 rad and 1 mm off (prior box 0.1 rad, 3 mm) to near the truth
    assert np.abs(np.asarray(result["params"])[3:] - pair.params[3:]).max() < 0.5
    assert np.abs(np.asarray(result["params"])[:3] - pair.params[:3]).max() < 0.01
