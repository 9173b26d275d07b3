"""Third-party model files: read from the pinned gymnasium-robotics and gymnasium wheels, or an
exported copy.

The suite never imports ``gymnasium_robotics`` or ``gymnasium`` and never downloads anything: it
reads the MJCF files that the installed *distributions* ship (found with ``importlib.metadata``,
so the packages' own imports never run) and edits them in code with ``mujoco.MjSpec``. No
XML or mesh of those wheels is committed to this repository. (``blind_deaf_piano``'s RoboPianist
files are the exception: its wheel does not install on Python 3.12, so they are vendored as
package data in ``envs_mjx/data/robopianist`` with their Apache-2.0 licence and notice. They are
addressed as ``robopianist/<name>`` (:data:`ROBOPIANIST_PREFIX`) and exported with the rest, so
that an exported folder holds every third-party file the suite reads.)

Two sources, both MIT-licensed: gymnasium-robotics (the Shadow Hand and Fetch models, with the
asset notices of its ``LICENSE.md``) and gymnasium (``half_cheetah.xml``, Copyright (c) 2016
OpenAI and (c) 2022 Farama Foundation). Paths of gymnasium's files start with ``gymnasium/``
(:data:`GYMNASIUM_PREFIX`), e.g. ``path("gymnasium/half_cheetah.xml")``; every other path is
relative to gymnasium-robotics' assets folder.

A host without that distribution (e.g. a bare GPU box) gets the files from a folder made by::

    python -m envs_mjx.assets export DIR

on a machine that has it, then points the suite at that folder with ``SCAFFOLDER_ASSETS=DIR``.
The export copies only :data:`SUITE_FILES`, :data:`GYMNASIUM_FILES` and
:data:`ROBOPIANIST_FILES` (about 2 MB) with the licence files and a ``MANIFEST.json`` naming the source versions and each file's SHA-256.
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

# The second source: gymnasium's MuJoCo models (blind_locomotion's HalfCheetah). Its files are
# addressed, and exported, under GYMNASIUM_PREFIX, next to gymnasium-robotics' folders.
GYMNASIUM = "gymnasium"
GYMNASIUM_VERSION = "1.4.0"
GYMNASIUM_PREFIX = "gymnasium/"
_GYMNASIUM_ASSETS = "gymnasium/envs/mujoco/assets"
_GYMNASIUM_WHEEL_LICENSE = "gymnasium-{version}.dist-info/licenses/LICENSE"
GYMNASIUM_LICENSE = "LICENSE.gymnasium"  # gymnasium's MIT licence, in the export
GYMNASIUM_FILES = ("half_cheetah.xml",)   # relative to gymnasium's assets folder

# The third source: RoboPianist's files vendored in this package (blind_deaf_piano), with their
# LICENSE and NOTICE; exported under ROBOPIANIST_PREFIX.
ROBOPIANIST_PREFIX = "robopianist/"
ROBOPIANIST_DIR = pathlib.Path(__file__).resolve().parent / "data" / "robopianist"
ROBOPIANIST_FILES = ("LICENSE", "NOTICE", "right_hand.xml", "left_hand.xml",
                     "twinkle-twinkle-trimmed.mid", "twinkle_goal.npy", "twinkle_fingering.npy")


class AssetError(FileNotFoundError):
    """The suite's asset files are missing or incomplete: the message says where to get them."""


def _missing_from(folder: pathlib.Path) -> list[str]:
    """The files an exported folder's manifest lists that are not there (any more)."""
    listed = json.loads((folder / MANIFEST).read_text()).get("files", {})
    return sorted(name for name in listed if not (folder / name).is_file())


def _installed_root(name: str, version: str, assets_folder: str) -> pathlib.Path:
    """The assets folder of the installed distribution ``name``, which must be ``version``."""
    try:
        dist = importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        raise AssetError(
            f"the {name} distribution is not installed and {ENV_VAR} is not set. Either "
            f"`pip install {name}=={version}`, or on a machine that has it run "
            f"`python -m envs_mjx.assets export DIR`, copy DIR here and set {ENV_VAR}=DIR"
        ) from None
    if dist.version != version:
        raise AssetError(f"{name} {dist.version} is installed but the suite is pinned "
                         f"to {version} (its models differ between releases); install "
                         f"{name}=={version} or set {ENV_VAR}")
    return pathlib.Path(dist.locate_file(assets_folder))


def _wheel_root() -> pathlib.Path:
    return _installed_root(DISTRIBUTION, PINNED_VERSION, _WHEEL_ASSETS)


def _gymnasium_root() -> pathlib.Path:
    return _installed_root(GYMNASIUM, GYMNASIUM_VERSION, _GYMNASIUM_ASSETS)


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
    """The absolute path of one asset file, e.g. ``path("hand/shared.xml")`` or
    ``path("gymnasium/half_cheetah.xml")``."""
    exported = bool(os.environ.get(ENV_VAR))
    from_gymnasium = relative.startswith(GYMNASIUM_PREFIX)
    if from_gymnasium and not exported:
        location = _gymnasium_root() / relative.removeprefix(GYMNASIUM_PREFIX)
    elif relative.startswith(ROBOPIANIST_PREFIX) and not exported:
        location = ROBOPIANIST_DIR / relative.removeprefix(ROBOPIANIST_PREFIX)
    else:
        location = root() / relative
    if not location.is_file():
        source = (f"{ENV_VAR}={os.environ[ENV_VAR]}" if exported
                  else GYMNASIUM if from_gymnasium else DISTRIBUTION)
        names = (SUITE_FILES + tuple(GYMNASIUM_PREFIX + f for f in GYMNASIUM_FILES)
                 + tuple(ROBOPIANIST_PREFIX + f for f in ROBOPIANIST_FILES))
        raise AssetError(f"asset {relative!r} not found in {source} ({location}); the "
                         f"suite's files are {', '.join(names)}")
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
    gymnasium_source = _gymnasium_root()
    for relative in GYMNASIUM_FILES:
        destination = target / (GYMNASIUM_PREFIX + relative)
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(gymnasium_source / relative, destination)
        copied.append(destination)
    for relative in ROBOPIANIST_FILES:
        destination = target / (ROBOPIANIST_PREFIX + relative)
        destination.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ROBOPIANIST_DIR / relative, destination)
        copied.append(destination)
    version = importlib.metadata.version(DISTRIBUTION)
    for name, wheel_licence, exported_licence in (
            (DISTRIBUTION, _WHEEL_LICENSE, PACKAGE_LICENSE),
            (GYMNASIUM, _GYMNASIUM_WHEEL_LICENSE, GYMNASIUM_LICENSE)):
        licence = pathlib.Path(importlib.metadata.distribution(name).locate_file(
            wheel_licence.format(version=importlib.metadata.version(name))))
        shutil.copyfile(licence, target / exported_licence)
        copied.append(target / exported_licence)
    manifest = {"source": f"{DISTRIBUTION}=={version}",
                "sources": [f"{DISTRIBUTION}=={version}",
                            f"{GYMNASIUM}=={importlib.metadata.version(GYMNASIUM)}"],
                "files": {p.relative_to(target).as_posix(): _sha256(p) for p in copied}}
    (target / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return copied + [target / MANIFEST]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs_mjx.assets", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    export_cmd = commands.add_parser("export", help="copy the suite's asset files into DIR")
    export_cmd.add_argument("directory", metavar="DIR")
    commands.add_parser("where", help="print the folders assets are read from")
    args = parser.parse_args(argv)
    if args.command == "export":
        files = export(args.directory)
        size = sum(f.stat().st_size for f in files)
        print(f"exported {len(files)} files ({size / 1e6:.1f} MB) to {args.directory}; "
              f"use them with {ENV_VAR}={pathlib.Path(args.directory).resolve()}")
    else:
        print(root())
        if not os.environ.get(ENV_VAR):   # an exported folder holds gymnasium's files too
            print(_gymnasium_root())
    return 0


if __name__ == "__main__":
    sys.exit(main())
