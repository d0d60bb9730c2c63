"""Wheel surgery for benchmarks/gpu_kit.sh: trimmed, re-compressed copies of downloaded wheels and a wheel of stub
modules, each a valid wheel (its own RECORD of sha256 hashes) that `pip install --no-index --no-deps --target DIR`
installs. The output is byte-for-byte reproducible: entries sorted, timestamps fixed, LZMA compression (ZIP method 14,
which pip unpacks with Python's zipfile; 25-30% smaller than deflate on these binaries).

    python benchmarks/gpu_kit_wheels.py trim SRC.whl OUT_DIR [--drop GLOB]... [--drop-assets-except GLOB]...
                                             [--add ARCNAME=FILE]...
    python benchmarks/gpu_kit_wheels.py stubs OUT_DIR
"""

import argparse
import base64
import fnmatch
import hashlib
import re
import sys
import zipfile
from pathlib import Path

LABEL = "gpukit"  # local version label of every wheel this script writes: 3.0.1 -> 3.0.1+gpukit
FIXED_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest a ZIP entry can carry
# Meshes, textures and environment maps: the data files --drop-assets-except removes unless a glob keeps them
ASSET_SUFFIXES = {
    ".glb",
    ".gltf",
    ".stl",
    ".obj",
    ".dae",
    ".ply",
    ".png",
    ".jpg",
    ".jpeg",
    ".hdr",
    ".exr",
    ".ktx",
    ".ktx2",
}


def record_line(name: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{name},sha256={digest},{len(data)}"


def write_wheel(path: Path, files: dict[str, tuple[bytes, int]], dist_info: str):
    """files: arcname -> (data, unix mode); RECORD is computed and appended."""
    record = f"{dist_info}/RECORD"
    lines = [record_line(n, data) for n, (data, _) in sorted(files.items()) if n != record]
    files = dict(files)
    files[record] = ("\n".join(lines + [f"{record},,"]).encode() + b"\n", 0o644)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_LZMA) as out:
        # RECORD last, as the wheel spec recommends; everything else sorted
        for name in sorted(files, key=lambda n: (n == record, n)):
            data, mode = files[name]
            info = zipfile.ZipInfo(name, FIXED_TIME)
            info.compress_type = zipfile.ZIP_LZMA
            info.external_attr = (0o100000 | mode) << 16
            info.create_system = 3  # unix, so that pip keeps the executable bits
            out.writestr(info, data)
    tmp.replace(path)


def relabel(name: str, old: str, new: str) -> str:
    """The dist-info directory's new name: {dist}-{version} -> {dist}-{version}+gpukit."""
    return new + name[len(old) :] if name.startswith(old + "/") else name


def trim(args):
    src = zipfile.ZipFile(args.wheel)
    m = re.match(r"(?P<dist>[^-]+)-(?P<version>[^-]+)-(?P<tags>.+)\.whl$", Path(args.wheel).name)
    if not m:
        sys.exit(f"error: {args.wheel} is not named like a wheel (dist-version-tags.whl)")
    dist, version, tags = m["dist"], m["version"], m["tags"]
    old_info, new_info = f"{dist}-{version}.dist-info", f"{dist}-{version}+{LABEL}.dist-info"
    files, dropped, dropped_bytes = {}, 0, 0
    for info in src.infolist():
        name = info.filename
        if name.endswith("/"):
            continue
        asset = Path(name).suffix.lower() in ASSET_SUFFIXES
        drop = any(fnmatch.fnmatch(name, g) for g in args.drop) or (
            args.drop_assets_except is not None
            and asset
            and not any(fnmatch.fnmatch(name, g) for g in args.drop_assets_except)
        )
        if drop:
            dropped, dropped_bytes = dropped + 1, dropped_bytes + info.file_size
            continue
        data = src.read(info)
        if name == f"{old_info}/METADATA":
            data = re.sub(rb"^Version: .*$", f"Version: {version}+{LABEL}".encode(), data, count=1, flags=re.M)
        mode = (info.external_attr >> 16) & 0o777 or 0o644
        files[relabel(name, old_info, new_info)] = (data, mode)
    for spec in args.add:
        arcname, _, file = spec.partition("=")
        files[arcname] = (Path(file).read_bytes(), 0o755)
    if f"{new_info}/WHEEL" not in files:
        sys.exit(f"error: {args.wheel} has no {old_info}/WHEEL")
    out = Path(args.out_dir) / f"{dist}-{version}+{LABEL}-{tags}.whl"
    write_wheel(out, files, new_info)
    kept = sum(len(d) for d, _ in files.values())
    print(
        f"{out.name}: kept {len(files)} files ({kept / 2**20:.1f} MiB unpacked), dropped {dropped} "
        f"({dropped_bytes / 2**20:.1f} MiB), added {len(args.add)}"
    )


# ------------------------------------------------------------------------------------------------------------- Stubs
# Modules that ManiSkill imports at module level (so `import mani_skill.envs` needs them) but that ppo.py's state-based
# PickCube-v1, PushCube-v1 and StackCube-v1 never use. Each stub imports; using anything in it raises NotInGPUKit (an
# ImportError) naming the package to install. module -> (pip package, names the importers take from it at import time)
STUBS = {
    "cv2": ("opencv-python", []),  # the digital-twin tasks' base_env.py: `import cv2`
    "matplotlib": ("matplotlib", []),
    "matplotlib.pyplot": ("matplotlib", []),  # place_sphere.py, renderer.py, jupyter_utils.py, pytorch_kinematics/ik.py
    "matplotlib.cm": ("matplotlib", []),  # pytorch_kinematics/ik.py: `from matplotlib import pyplot as plt, cm as cm`
    "matplotlib.animation": ("matplotlib", []),  # jupyter_utils.py: `from matplotlib import animation`
    "IPython": ("ipython", []),
    "IPython.display": ("ipython", ["HTML", "display"]),  # jupyter_utils.py: `from IPython.display import HTML, ...`
    "scipy": ("scipy", []),
    "scipy.linalg": ("scipy", []),  # arm_pytorch_utilities/linalg.py (a sqrtm; pytorch_kinematics imports it)
    "scipy.spatial": ("scipy", []),
    "scipy.spatial.transform": ("scipy", ["Rotation"]),  # geometry.py (OpenCabinetDrawer's transform_points)
}
STUB_SOURCE = '''"""Stub of {module} in ppo.py's GPU kit (benchmarks/gpu_kit.sh), which leaves {package} out. ManiSkill
imports it at module level, but the state-based PickCube-v1, PushCube-v1 and StackCube-v1 never use it. Using it
raises."""


class NotInGPUKit(ImportError):
    pass


def _fail(what):
    raise NotInGPUKit(f"{{what}}: {package} is not installed (ppo.py's GPU kit carries a stub of {module} that "
                      "fails when used); pip install {package}")


class _Missing:
    def __init__(self, name):
        self._name = name

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        _fail(f"{{self._name}}.{{attr}}")

    def __call__(self, *args, **kwargs):
        _fail(self._name)

    def __getitem__(self, key):
        _fail(self._name)

    def __iter__(self):
        _fail(self._name)


{names}
{submodules}

def __getattr__(name):
    if name.startswith("__"):
        raise AttributeError(name)
    _fail(f"{module}.{{name}}")
'''


def stubs(args):
    files = {}
    for module, (package, names) in STUBS.items():
        children = sorted(m.rsplit(".", 1)[1] for m in STUBS if m.rpartition(".")[0] == module)
        source = STUB_SOURCE.format(
            module=module,
            package=package,
            names="".join(f'{n} = _Missing("{module}.{n}")\n' for n in names),
            submodules="".join(f"from . import {c}  # noqa: E402\n" for c in children),
        )
        is_package = bool(children) or "." not in module
        path = module.replace(".", "/") + ("/__init__.py" if is_package else ".py")
        files[path] = (source.encode(), 0o644)
    version = "1.0"
    info = f"gpu_kit_stubs-{version}+{LABEL}.dist-info"
    top = sorted({m.split(".")[0] for m in STUBS})
    files[f"{info}/METADATA"] = (
        f"Metadata-Version: 2.1\nName: gpu_kit_stubs\nVersion: {version}+{LABEL}\nSummary: "
        "stubs of modules ManiSkill imports but ppo.py's GPU kit leaves out: "
        f"{', '.join(top)}\n".encode(),
        0o644,
    )
    files[f"{info}/WHEEL"] = (
        b"Wheel-Version: 1.0\nGenerator: benchmarks/gpu_kit_wheels.py\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
        0o644,
    )
    files[f"{info}/top_level.txt"] = ("\n".join(top).encode() + b"\n", 0o644)
    out = Path(args.out_dir) / f"gpu_kit_stubs-{version}+{LABEL}-py3-none-any.whl"
    write_wheel(out, files, info)
    print(f"{out.name}: stubs of {', '.join(STUBS)}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("trim", help="a trimmed, LZMA-compressed copy of a wheel, version labelled +gpukit")
    t.add_argument("wheel")
    t.add_argument("out_dir")
    t.add_argument("--drop", action="append", default=[], help="glob of archive names to leave out")
    t.add_argument(
        "--drop-assets-except",
        action="append",
        default=None,
        help="leave out every mesh/texture/environment map except those matching this glob",
    )
    t.add_argument("--add", action="append", default=[], help="ARCNAME=FILE: add (or replace) a file")
    s = sub.add_parser("stubs", help="the wheel of stub modules")
    s.add_argument("out_dir")
    args = parser.parse_args()
    {"trim": trim, "stubs": stubs}[args.command](args)


if __name__ == "__main__":
    main()
