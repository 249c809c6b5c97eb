"""The argument parser: every command's flags, kebab-case, with defaults shown in ``--help``."""

from __future__ import annotations

import argparse

from ..core.settings import add_correction_args, positive_int
from ..outputs import SOURCE_PATH_MODES
from .scenes import _frame_count


# ---- parser -------------------------------------------------------------------------------------
def _common_options() -> argparse.ArgumentParser:
    """``-v`` / ``-q``, shared by every command."""
    common = argparse.ArgumentParser(add_help=False)
    group = common.add_mutually_exclusive_group()
    group.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="also show Warp's start-up banner, module loads and CUDA probe, and the traceback of an "
        "unexpected error (default: off)",
    )
    group.add_argument(
        "-q", "--quiet", action="store_true", help="nothing on stdout; warnings and errors still go to stderr"
    )
    return common


# ---- options several commands take: each declared here once ------------------------------------------
#: What ``--device`` names on a command that corrects on any backend (``wvp correct``, ``wvp demo``).
CORRECT_DEVICES = "auto|cpu|cuda|cuda:N|opencl|opencl:P:D"


def _add_device(parser, *, default: str = "auto", devices: str = CORRECT_DEVICES, where: str = "") -> None:
    """``--device`` (resolved by :func:`wvp.cli.device.resolve_device`): the ``devices`` it takes, and
    ``where`` the work runs when that needs saying."""
    parser.add_argument("--device", default=default,
                        help=f"{devices}{' ' + where if where else ''} (default: %(default)s)")


def _add_source_path(parser, *, out: str = "OUT", source: str = "IN") -> None:
    """``--source-path``: how the written root file ``out`` names the input ``source`` in its sublayers."""
    parser.add_argument(
        "--source-path",
        choices=SOURCE_PATH_MODES,
        default="as-given",
        help=f"how {out} names {source} in its sublayers: as typed (a relative path made relative to {out}'s "
        "folder, links kept), always relative, or absolute (default: %(default)s)",
    )


def _add_log_progress(parser) -> None:
    """``--log-progress``: plain progress lines instead of a bar."""
    parser.add_argument(
        "--log-progress",
        action="store_true",
        help="plain progress lines for farm logs (default: a bar on a terminal)",
    )


def _add_mask(parser) -> None:
    """``--mask``: the meshes a command reads."""
    parser.add_argument(
        "--mask",
        metavar="PATHS",
        default=None,
        help="comma-separated prim paths: a mesh, or any prim for the animated meshes beneath it "
        "(default: every animated mesh)",
    )


def _add_no_weld(parser) -> None:
    """``--no-weld``: coincident points stay separate vertices."""
    parser.add_argument(
        "--no-weld", action="store_true", help="do not weld coincident points (seams) (default: weld)"
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``wvp`` parser: one sub-parser per command, each taking ``-v`` / ``-q``."""
    common = [_common_options()]
    parser = argparse.ArgumentParser(
        prog="wvp", description="Restore lost volume in animated meshes (USD in, sparse corrected USD out)."
    )
    parser.add_argument("--version", action="version", version=f"wvp {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    _add_correct(sub, common)
    _add_cluster(sub, common)
    _add_farm(sub, common)
    _add_inspection(sub, common)
    _add_scenes(sub, common)
    sub.add_parser(
        "bench",
        help="benchmarks (forwarded to wvp.bench; `wvp bench usd` for the USD cache; -v/-q as everywhere)",
        add_help=False,
    )
    return parser


def _version() -> str:
    from .. import __version__

    return __version__


def _add_correct(sub, common) -> None:
    """``wvp correct``."""
    c = sub.add_parser(
        "correct",
        parents=common,
        help="correct a USD stage and write a non-destructive corrected layer",
        description="Correct every animated mesh of IN; write OUT (sublayers OUT.wvp.usdc over "
        "IN) or, with --flatten, one standalone file. Missing output folders are created.",
    )
    c.add_argument("input", metavar="IN", help="a USD file (.usd/.usda/.usdc/.usdz) or an Ar identifier")
    c.add_argument("-o", "--output", metavar="OUT", required=True, help="the file to open (e.g. shot.usda)")
    add_correction_args(c)
    c.add_argument(
        "-f",
        "--frames",
        metavar="FRAMESPEC",
        default=None,
        help="authored time samples to correct, e.g. 1:100x2, within the authored ones (default: every "
        "authored time sample in the stage's range); the rest pose stays the shot's",
    )
    c.add_argument(
        "--rest",
        type=float,
        metavar="FRAME",
        default=None,
        help="point caches: the authored time code whose points are the rest pose (default: the authored "
        "default value, else the first authored sample)",
    )
    _add_mask(c)
    c.add_argument(
        "--exclude", metavar="PATHS", default=None, help="comma-separated prims whose meshes are left alone (default: none)"
    )
    c.add_argument(
        "--weights",
        metavar="PRIMVAR",
        default=None,
        help="per-point weights in [0, 1] from this vertex primvar (e.g. wvp:weight; 0: the point does not "
        "move); default: none",
    )
    c.add_argument(
        "--prefix",
        metavar="SRC=DST",
        action="append",
        default=None,
        help="move the override's prims from SRC to DST (repeatable), to sublayer it into a shot "
        "(default: none)",
    )
    c.add_argument(
        "--qc",
        action="store_true",
        help="also write OUT.wvp.qc.usdc: primvars:wvp:displacement and a displayColor heat map (default: off)",
    )
    c.add_argument(
        "--display",
        choices=("displacement", "cluster", "weight"),
        default=None,
        help="write OUT.wvp.qc.usdc showing this: the displacement heat map (as --qc) or, with --method local, "
        "primvars:wvp:cluster per face or primvars:wvp:weight per point, each with its displayColor "
        "(default: none)",
    )
    _add_device(c)
    c.add_argument("--flatten", action="store_true", help="write one standalone flattened file (default: off)")
    _add_source_path(c)
    c.add_argument(
        "--normals",
        choices=("recompute", "block", "keep"),
        default="recompute",
        help="what to do with authored normals (default: recompute, same interpolation)",
    )
    _add_no_weld(c)
    c.add_argument(
        "--report", metavar="REPORT.json", default=None, help="write a JSON report (default: none)"
    )
    c.add_argument(
        "--strict",
        action="store_true",
        help="fail (exit 1, nothing written) on a mesh that cannot be corrected (open, degenerate, "
        "mis-wound) or did not converge, instead of skipping it or warning (default: skip and warn)",
    )
    c.add_argument(
        "--chunk-frames",
        type=positive_int,
        default=None,
        help="frames per streamed chunk (default: about 1.5M point-frames, at most 64)",
    )
    c.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="chunks corrected concurrently (default: CPU cores up to 4 on cpu, 1 on a GPU)",
    )
    _add_log_progress(c)
    c.add_argument(
        "--clusters-from",
        metavar="CLUSTERS.json",
        default=None,
        help="--method local: the clusters of `wvp cluster` (farm chunks then agree with the whole shot); "
        "default: each mesh's clusters from its whole shot",
    )
    c.add_argument(
        "--layer-only",
        action="store_true",
        help="farm chunk job: write only the override layer for these frames at OUT (e.g. "
        "shot.1001-1250.wvp.usdc), to be stitched by `wvp merge` (default: off)",
    )


def _add_cluster(sub, common) -> None:
    """``wvp cluster``: the local method's clusters of a shot, for ``wvp correct --clusters-from``."""
    from ..core.settings import add_correction_args

    cl = sub.add_parser(
        "cluster",
        parents=common,
        help="the local method's clusters of every animated mesh, from the whole shot, as JSON (for "
        "`wvp correct --method local --clusters-from`)",
        description="Compute the deformation clusters (thesis ch. 4) of every animated mesh of IN from all its "
        "authored samples and write them to OUT.json, so that farm chunks (wvp correct -f ... --layer-only "
        "--clusters-from OUT.json) use the clusters of the whole shot.",
    )
    cl.add_argument("input", metavar="IN", help="a USD file (.usd/.usda/.usdc/.usdz) or an Ar identifier")
    cl.add_argument("-o", "--output", metavar="CLUSTERS.json", required=True, help="the clusters file to write")
    add_correction_args(cl, reference=False)
    cl.set_defaults(method="local")  # the clusters and their measure are the local method's
    _add_mask(cl)
    cl.add_argument("--exclude", metavar="PATHS", default=None, help="comma-separated prims left out (default: none)")
    cl.add_argument("--rest", type=float, metavar="FRAME", default=None,
                    help="point caches: the authored time code of the rest pose (default: as wvp correct)")
    _add_no_weld(cl)
    _add_device(cl, default="cpu", devices="cpu|cuda|cuda:N", where="(the Warp device of the Eq. 4.1 measure)")


def _add_farm(sub, common) -> None:
    """``wvp merge`` and ``wvp batch``."""
    g = sub.add_parser(
        "merge",
        parents=common,
        help="stitch the chunk layers of one shot into OUT.usda (sublayers OUT.wvp.usdc over the original)",
        description="Stitch chunk layers written by `wvp correct --layer-only` (UsdUtils.StitchLayers; the "
        "source's time codes per second and frame range kept) into OUT.wvp.usdc and write OUT.usda over the "
        "original. The chunks must come from one shot with one set of options and tile its frames without "
        "gaps or overlaps.",
    )
    g.add_argument("chunks", metavar="CHUNK", nargs="+", help="chunk layers of one shot")
    g.add_argument("-o", "--output", metavar="OUT", required=True, help="the file to open (e.g. shot.usda)")
    _add_source_path(g, source="the original")

    b = sub.add_parser(
        "batch",
        parents=common,
        help="correct many shots on Dask distributed (needs wvp[dask])",
        description="Split every SHOT into mesh x frame-range chunks, run them on a Dask LocalCluster (or "
        "the cluster at --scheduler), retry failures, keep chunks already written, and merge each shot into "
        "DIR/<shot>.usda; a JSON summary goes to DIR/wvp-batch.json. --method local: one clusters task per "
        "shot (DIR/<shot>/clusters.json, `wvp cluster`) runs before its chunks, which all read it. Exit 0: all "
        "merged; 1: a chunk or merge "
        "failed (the summary lists it); 3: merged, a mesh did not converge.",
    )
    b.add_argument("shots", metavar="SHOT", nargs="+", help="USD files or globs (quote globs)")
    b.add_argument("--out-dir", metavar="DIR", required=True, help="where chunks, outputs and the summary go")
    where = b.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, default=None,
                       help="LocalCluster worker processes (default: CPU cores)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                       help="an existing Dask scheduler (dask-scheduler, dask-jobqueue, Kubernetes) "
                       "(default: none, a LocalCluster)")
    b.add_argument("--chunk-frames", type=positive_int, default=100,
                   help="authored samples per chunk (default: 100)")
    b.add_argument("--retries", type=int, default=2, help="tries again after a failure (default: 2)")
    _add_device(b, default="cpu", devices="cpu|cuda|cuda:N",
                where="on the workers; cuda tasks ask for resources GPU=1")
    add_correction_args(b)
    _add_source_path(b, out="DIR/<shot>.usda", source="the original")


def _add_inspection(sub, common) -> None:
    """``wvp inspect`` and ``wvp check``."""
    i = sub.add_parser(
        "inspect",
        parents=common,
        help="a table of the animated meshes of a stage",
        description="List every animated mesh of IN: points, faces, shells, open loops, welded seams, frames "
        "and the volume range relative to the rest pose.",
    )
    i.add_argument("input", metavar="IN", help="a USD file or an Ar identifier")
    _add_mask(i)
    i.add_argument(
        "-f", "--frames", metavar="FRAMESPEC", default=None, help="frames to measure (default: every authored time sample)"
    )
    _add_no_weld(i)

    k = sub.add_parser(
        "check",
        parents=common,
        help="validate a stage with UsdValidation (non-zero exit on errors)",
        description="Run every registered UsdValidation validator on FILE (no filter); exit 1 on an error, "
        "0 with warnings only.",
    )
    k.add_argument("file", metavar="FILE", help="the USD file to validate")
    k.add_argument(
        "--baseline",
        metavar="IN",
        default=None,
        help="the input stage: errors it has already are reported as inherited, not failures (default: none)",
    )


def _add_scenes(sub, common) -> None:
    """``wvp demo``, ``wvp plot``, ``wvp preview`` and ``wvp scenes``."""
    d = sub.add_parser(
        "demo", parents=common, help="correct the bundled demo scene and write the result into a directory"
    )
    d.add_argument("-o", "--output-dir", default="wvp-demo-out", help="created when missing (default: ./wvp-demo-out)")
    _add_device(d)
    _add_log_progress(d)

    pl = sub.add_parser(
        "plot",
        parents=common,
        help="draw volume before/after/target over time per mesh from a report (PNG; needs wvp[plot])",
    )
    pl.add_argument("report", metavar="REPORT.json")
    pl.add_argument("-o", "--output", metavar="PNG", required=True, help="the PNG to write")
    pl.add_argument("--dpi", type=positive_int, default=100, help="resolution (default: 100)")

    pv = sub.add_parser(
        "preview",
        parents=common,
        help="render input | corrected | displacement heat map, headless (PNG; needs wvp[preview])",
    )
    pv.add_argument("input", metavar="IN")
    pv.add_argument("corrected", metavar="OUT.usda")
    pv.add_argument("-o", "--output", metavar="PNG", required=True, help="the PNG strip to write")
    pv.add_argument(
        "-f",
        "--frames",
        metavar="FRAMESPEC",
        default=None,
        help="one row per time code, e.g. 6,12,18 (default: the frame where a point moved most)",
    )
    pv.add_argument("--width", type=positive_int, default=320, help="pixels of one panel (default: 320)")
    pv.add_argument("--height", type=positive_int, default=240, help="pixels of one panel (default: 240)")
    _add_device(pv, default="cpu", devices="cpu|cuda|cuda:N", where="(the Warp device that casts the rays)")

    sc = sub.add_parser(
        "scenes",
        parents=common,
        help="the thesis's animated scenes: list them, or build one as a USD point cache",
    )
    sc_sub = sc.add_subparsers(dest="scenes_command", metavar="ACTION", required=True)
    sc_sub.add_parser("list", parents=common, help="the scenes: model, points, triangles, motion")
    sb = sc_sub.add_parser("build", parents=common, help="write one scene as a USD point cache")
    sb.add_argument("name", metavar="NAME", help="a scene of `wvp scenes list`, e.g. cylinder1-bend")
    sb.add_argument("-o", "--output", metavar="FILE", required=True, help="the USD file to write (.usdc/.usda)")
    sb.add_argument("--frames", type=_frame_count, default=24,
                    help="frames at time codes 1..N, 24 per second, the rest pose first (default: 24)")
