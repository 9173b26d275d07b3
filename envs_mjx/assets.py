"""Third-party model files: read from the pinned gymnasium-robotics wheel, or an exported copy.

The suite never imports ``gymnasium_robotics`` and never downloads anything: it reads the MJCF
files that the installed *distribution* ships (found with ``importlib.metadata``, so the
package's own imports never run) and edits them in code with ``mujoco.MjSpec``. No third-party
XML or mesh is committed to this repository.

A host without that distribution (e.g. a bare GPU box) gets the files from a folder made by::

    python -m envs_mjx.assets export DIR

on a machine that has it, then points the suite at that folder with ``SCAFFOLDER_ASSETS=DIR``.
The export copies only :data:`SUITE_FILES` (about 2 MB) with both licence files and a
``MANIFEST.json`` naming the source version and each file's SHA-256.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.metadata
import json
import os
import pathlib
import shutil
import sys

ENV_VAR = "SCAFFOLDER_ASSETS"
DISTRIBUTION = "gymnasium-robotics"
PINNED_VERSION = "1.4.2"
# Where the distribution keeps its model files, relative to its install root.
_WHEEL_ASSETS = "gymnasium_robotics/envs/assets"
_WHEEL_LICENSE = "gymnasium_robotics-{version}.dist-info/licenses/LICENSE"
PACKAGE_LICENSE = "LICENSE.gymnasium-robotics"  # the package's MIT licence, in the export
MANIFEST = "MANIFEST.json"

# Every file the suite reads, relative to the assets root ("*" patterns allowed). The Shadow
# Hand scenes are loaded without their meshes and textures (the MJX hand collides and renders
# through primitives only), so only their XML is needed. The fetch files (XML, meshes and the
# block texture its shared.xml names) serve the pick-and-place tasks. LICENSE.md holds the
# asset notices and must travel with the XML.
SUITE_FILES = (
    "LICENSE.md",
    "hand/manipulate_block_touch_sensors.xml",
    "hand/manipulate_pen_touch_sensors.xml",
    "hand/shared.xml",
    "hand/shared_asset.xml",
    "hand/shared_touch_sensors_92.xml",
    "hand/robot_touch_sensors_92.xml",
    "fetch/*.xml",
    "stls/fetch/*.stl",
    "textures/block.png",
)


class AssetError(FileNotFoundError):
    """The suite's asset files are missing or incomplete: the message says where to get them."""


def _missing_from(folder: pathlib.Path) -> list[str]:
    """The files an exported folder's manifest lists that are not there (any more)."""
    listed = json.loads((folder / MANIFEST).read_text()).get("files", {})
    return sorted(name for name in listed if not (folder / name).is_file())


def _wheel_root() -> pathlib.Path:
    try:
        dist = importlib.metadata.distribution(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        raise AssetError(
            f"the {DISTRIBUTION} distribution is not installed and {ENV_VAR} is not set. Either "
            f"`pip install {DISTRIBUTION}=={PINNED_VERSION}`, or on a machine that has it run "
            f"`python -m envs_mjx.assets export DIR`, copy DIR here and set {ENV_VAR}=DIR"
        ) from None
    if dist.version != PINNED_VERSION:
        raise AssetError(f"{DISTRIBUTION} {dist.version} is installed but the suite is pinned "
                         f"to {PINNED_VERSION} (its models differ between releases); install "
                         f"{DISTRIBUTION}=={PINNED_VERSION} or set {ENV_VAR}")
    return pathlib.Path(dist.locate_file(_WHEEL_ASSETS))


def root() -> pathlib.Path:
    """The folder the suite reads assets from: ``$SCAFFOLDER_ASSETS`` if set, else the wheel's."""
    override = os.environ.get(ENV_VAR)
    if override:
        folder = pathlib.Path(override).expanduser()
        if not (folder / MANIFEST).is_file():
            raise AssetError(
                f"{ENV_VAR}={override!r} is not an exported asset folder (no {MANIFEST}); make one "
                f"with `python -m envs_mjx.assets export DIR`")
        missing = _missing_from(folder)
        if missing:
            raise AssetError(
                f"{ENV_VAR}={override!r} lacks {len(missing)} of its files ({', '.join(missing[:3])}"
                f"{', ...' if len(missing) > 3 else ''}); export the folder again with "
                f"`python -m envs_mjx.assets export DIR`")
        return folder
    return _wheel_root()


def path(relative: str) -> pathlib.Path:
    """The absolute path of one asset file, e.g. ``path("hand/shared.xml")``."""
    location = root() / relative
    if not location.is_file():
        source = f"{ENV_VAR}={os.environ[ENV_VAR]}" if os.environ.get(ENV_VAR) else DISTRIBUTION
        raise AssetError(f"asset {relative!r} not found in {source} ({location}); the "
                                f"suite's files are {', '.join(SUITE_FILES)}")
    return location


def suite_files(source: pathlib.Path) -> list[str]:
    """The relative paths of every file :data:`SUITE_FILES` names under ``source``."""
    found = []
    for pattern in SUITE_FILES:
        matches = sorted(p.relative_to(source).as_posix() for p in source.glob(pattern))
        if not matches:
            raise FileNotFoundError(f"{source} has no file matching {pattern!r}")
        found.extend(matches)
    return found


def _sha256(file: pathlib.Path) -> str:
    return hashlib.sha256(file.read_bytes()).hexdigest()


def export(directory: str | os.PathLike) -> list[pathlib.Path]:
    """Copy the suite's files from the installed wheel into ``directory``; returns the copies."""
    source = _wheel_root()
    target = pathlib.Path(directory).expanduser().resolve()
    if target == source.resolve():
        raise ValueError(f"cannot export the assets onto their own source folder {source}")
    copied = []
    for relative in suite_files(source):
        destination = target / relative
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source / relative, destination)
        copied.append(destination)
    version = importlib.metadata.version(DISTRIBUTION)
    licence = pathlib.Path(importlib.metadata.distribution(DISTRIBUTION).locate_file(
        _WHEEL_LICENSE.format(version=version)))
    shutil.copyfile(licence, target / PACKAGE_LICENSE)
    copied.append(target / PACKAGE_LICENSE)
    manifest = {"source": f"{DISTRIBUTION}=={version}",
                "files": {p.relative_to(target).as_posix(): _sha256(p) for p in copied}}
    (target / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return copied + [target / MANIFEST]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs_mjx.assets", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    export_cmd = commands.add_parser("export", help="copy the suite's asset files into DIR")
    export_cmd.add_argument("directory", metavar="DIR")
    commands.add_parser("where", help="print the folder assets are read from")
    args = parser.parse_args(argv)
    if args.command == "export":
        files = export(args.directory)
        size = sum(f.stat().st_size for f in files)
        print(f"exported {len(files)} files ({size / 1e6:.1f} MB) to {args.directory}; "
              f"use them with {ENV_VAR}={pathlib.Path(args.directory).resolve()}")
    else:
        print(root())
    return 0


if __name__ == "__main__":
    sys.exit(main())
