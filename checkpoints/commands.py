"""`opa checkpoints list | download | verify | path | register`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict, List

from opa.commands import Command


def _common(p: argparse.ArgumentParser) -> None:
    # SUPPRESS: `opa checkpoints` has list's options too (list is the default); an unset sub-command
    # default must not overwrite `opa checkpoints --manifest X list`.
    p.add_argument("--manifest", type=Path, default=argparse.SUPPRESS,
                   help="manifest file (default: checkpoints/manifest.json, or $OPA_CHECKPOINT_MANIFEST)")
    p.add_argument("--cache", type=Path, default=argparse.SUPPRESS,
                   help="cache root (default: $OPA_CACHE, else $XDG_CACHE_HOME/opa, else ~/.cache/opa)")


def _registry(args: argparse.Namespace):
    from checkpoints.registry import Registry

    return Registry(manifest_path=getattr(args, "manifest", None), cache_dir=getattr(args, "cache", None))


def _human_size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _metric_rank(key: str) -> int:
    # Held-out numbers first (what a user picks a checkpoint by), then the training cost.
    if any(t in key for t in ("success", "test", "val")):
        return 0
    return 1 if "wall" in key else 2


def _metrics_text(metrics: Dict[str, Any], limit: int = 3) -> str:
    flat = []
    ranked = sorted(metrics.items(), key=lambda kv: _metric_rank(kv[0]))
    for k, v in ranked:
        if isinstance(v, float):
            flat.append(f"{k}={v:.3g}")
        elif isinstance(v, (int, str, bool)):
            flat.append(f"{k}={v}")
    more = len(metrics) - min(limit, len(flat))
    return " ".join(flat[:limit]) + (f" (+{more} more)" if more > 0 else "") if flat else "-"


def _table(rows: List[List[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def _add_list(p: argparse.ArgumentParser) -> None:
    _common(p)


def _run_list(args: argparse.Namespace) -> int:
    reg = _registry(args)
    rows = [["NAME", "SIZE", "LOCAL", "METRICS"]]
    for e in reg.manifest().entries:
        where = []
        for loc in ("shipped", "cached"):
            c = reg.check(e, loc)
            if c.present:
                where.append(loc if c.ok else f"{loc}(BAD)")
        rows.append([e.name, _human_size(e.size), ",".join(where) or "not local", _metrics_text(e.metrics)])
    print(_table(rows) if len(rows) > 1 else f"no checkpoints in {reg.manifest_path}")
    return 0


def _add_download(p: argparse.ArgumentParser) -> None:
    p.add_argument("name")
    p.add_argument("--url", default=None, help="download from this URL instead of the manifest's URLs")
    p.add_argument("--force", action="store_true", help="download again even if a verified copy exists")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds without data before an attempt fails")
    p.add_argument("--retries", type=int, default=3, help="extra attempts per URL (exponential backoff)")
    _common(p)


def _run_download(args: argparse.Namespace) -> int:
    from checkpoints.download import DownloadError, RetryPolicy

    reg = _registry(args)
    e = reg.entry(args.name)
    shipped = reg.check(e, "shipped")
    if shipped.ok and not args.force:
        print(f"{args.name} ships with the repo at {shipped.path} (verified); nothing to download "
              f"(--force downloads a copy into {reg.cached_path(e)})")
        return 0
    try:
        out = reg.download(args.name, url=args.url, force=args.force,
                           policy=RetryPolicy(timeout_s=args.timeout, retries=args.retries))
    except DownloadError as exc:
        print(f"opa: error: {exc}", file=sys.stderr)
        return 1
    print(out)
    return 0


def _add_verify(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", nargs="?", default=None, help="one checkpoint (default: all)")
    _common(p)


def _run_verify(args: argparse.Namespace) -> int:
    reg = _registry(args)
    names = [args.name] if args.name else reg.manifest().names
    bad = False
    for name in names:
        e = reg.entry(name)
        checks = reg.verify(name)
        for c in checks:
            if not c.present:
                continue
            if c.ok:
                print(f"{name}  {c.location}  OK  {c.path}")
            else:
                bad = True
                got = c.actual_sha256 or f"size {c.actual_size}"
                print(f"{name}  {c.location}  MISMATCH  {c.path}  expected sha256 {e.sha256} size {e.size}, got {got}")
        if not any(c.present for c in checks):
            print(f"{name}  not local  (opa checkpoints download {name})")
            bad = bad or args.name is not None
    return 1 if bad else 0


def _add_path(p: argparse.ArgumentParser) -> None:
    p.add_argument("name")
    p.add_argument("--offline", action="store_true", help="never download (also: OPA_OFFLINE=1)")
    _common(p)


def _run_path(args: argparse.Namespace) -> int:
    from checkpoints.download import DownloadError

    try:
        print(_registry(args).path(args.name, offline=True if args.offline else None))
    except DownloadError as exc:
        print(f"opa: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _add_register(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="checkpoint file (put it in checkpoints/ to ship it)")
    p.add_argument("--name", default=None, help="default: the `name` in --meta, else the file's stem")
    p.add_argument("--meta", type=Path, required=True, help="*.train.json with metrics, config, data_seed")
    p.add_argument("--url", action="append", default=None,
                   help="download URL (repeatable; default ${OPA_CHECKPOINT_BASE_URL}/FILE)")
    p.add_argument("--licence", default=None, help="licence of the weights (default MIT)")
    p.add_argument("--manifest", type=Path, default=None, help="manifest to update (default checkpoints/manifest.json)")


def _run_register(args: argparse.Namespace) -> int:
    from checkpoints.register import DEFAULT_LICENCE, default_name, register
    from checkpoints.registry import DEFAULT_MANIFEST

    manifest = args.manifest or DEFAULT_MANIFEST
    name = args.name or default_name(args.meta, args.file)
    e = register(args.file, name, args.meta, manifest, urls=args.url, licence=args.licence or DEFAULT_LICENCE)
    if args.file.resolve().parent != Path(manifest).resolve().parent:
        print(f"note: {args.file} is not next to {manifest}, so it will not count as shipped", file=sys.stderr)
    print(f"registered {e.name}: {e.file} {e.size} bytes sha256 {e.sha256} in {manifest}")
    return 0


COMMANDS = [
    Command("checkpoints", "list", "table of checkpoints: name, size, shipped/cached, metrics", _add_list, _run_list,
            default=True),
    Command("checkpoints", "download", "download a checkpoint into the cache (checksummed, resumable)",
            _add_download, _run_download),
    Command("checkpoints", "verify", "check shipped and cached copies against the manifest sha256",
            _add_verify, _run_verify),
    Command("checkpoints", "path", "print a verified local file for a checkpoint (downloads if needed)",
            _add_path, _run_path),
    Command("checkpoints", "register", "add/update a manifest entry (sha256, size, training metadata)",
            _add_register, _run_register),
]
