"""`opa checkpoints list | download | verify | path | register | info | export`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict, List

from opa.cli.framework import Command


def _common(p: argparse.ArgumentParser) -> None:
    # SUPPRESS: `opa checkpoints` has list's options too (list is the default); an unset sub-command
    # default must not overwrite `opa checkpoints --manifest X list`.
    p.add_argument("--manifest", type=Path, default=argparse.SUPPRESS,
                   help="manifest file (default: checkpoints/manifest.json, or $OPA_CHECKPOINT_MANIFEST)")
    p.add_argument("--cache", type=Path, default=argparse.SUPPRESS,
                   help="cache root (default: $OPA_CACHE, else $XDG_CACHE_HOME/opa, else ~/.cache/opa)")


def _registry(args: argparse.Namespace):
    from checkpoints.resolution import Registry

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
    from checkpoints.entry_from_training import DEFAULT_LICENCE, default_name, register
    from checkpoints.resolution import DEFAULT_MANIFEST

    manifest = args.manifest or DEFAULT_MANIFEST
    name = args.name or default_name(args.meta, args.file)
    e = register(args.file, name, args.meta, manifest, urls=args.url, licence=args.licence or DEFAULT_LICENCE)
    if args.file.resolve().parent != Path(manifest).resolve().parent:
        print(f"note: {args.file} is not next to {manifest}, so it will not count as shipped", file=sys.stderr)
    print(f"registered {e.name}: {e.file} {e.size} bytes sha256 {e.sha256} in {manifest}")
    return 0


# the card ships next to the manifest in the checkpoints package (this module moved to opa/cli/)
MODEL_CARD = Path(__file__).resolve().parents[2] / "checkpoints" / "MODEL_CARD.md"


def _facts(reg, e) -> str:
    """The named entry as text: what the card's numbers refer to."""
    import json

    local = []
    for loc in ("shipped", "cached"):
        c = reg.check(e, loc, hash_it=True)
        if c.present:
            local.append(f"{loc} {c.path} ({'verified' if c.ok else 'DOES NOT MATCH'})")
    trained = {k: v for k, v in e.trained_on.items() if k != "policy_config"}
    lines = [
        f"# {e.name}",
        f"- file: {e.file} ({_human_size(e.size)}, {e.size} bytes)",
        f"- sha256: {e.sha256}",
        f"- sources: {', '.join(e.urls)}",
        f"- local copies: {'; '.join(local) or 'none (opa checkpoints download ' + e.name + ')'}",
        f"- licence: {e.licence}",
        f"- manifest: {reg.manifest_path}",
        "",
        "## trained_on",
        "```json",
        json.dumps(trained, indent=2),
        "```",
        "## metrics",
        "```json",
        json.dumps(e.metrics, indent=2),
        "```",
    ]
    return "\n".join(lines)


def _card_text() -> str:
    try:
        return MODEL_CARD.read_text()
    except FileNotFoundError:
        raise ValueError(f"model card {MODEL_CARD} is missing") from None


def _add_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("name")
    p.add_argument("--json", action="store_true", help="print {entry, card} as JSON")
    _common(p)


def _run_info(args: argparse.Namespace) -> int:
    reg = _registry(args)
    e = reg.entry(args.name)
    if args.json:
        import json

        print(json.dumps({"entry": e.to_dict(), "card": _card_text()}, indent=2))
        return 0
    print(_facts(reg, e))
    print()
    print(_card_text())
    return 0


def _add_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, help="folder to write (must not exist or be empty)")
    p.add_argument("--name", action="append", default=None, help="checkpoint to export (repeatable; default: all)")
    p.add_argument("--repo", default=None, help="Hub repo OWNER/REPO: adds hf://OWNER/REPO/FILE@REVISION to the exported entries")
    p.add_argument("--revision", default="main",
                   help="revision for the hf:// source (default main; after uploading, pin the commit hash)")
    _common(p)


def _hub_front_matter(entries) -> str:
    licences = sorted({e.licence.lower() for e in entries})
    return "\n".join([
        "---",
        f"license: {licences[0] if len(licences) == 1 else 'other'}",
        "library_name: pytorch",
        "pipeline_tag: robotics",
        "tags:",
        "  - robotics",
        "  - maniskill",
        "  - object-preference-adaptation",
        "---",
        "",
    ])


def _run_export(args: argparse.Namespace) -> int:
    import json
    import shutil

    from checkpoints.hub import parse_hub_url
    from checkpoints.manifest import MANIFEST_FORMAT

    reg = _registry(args)
    names = args.name or reg.manifest().names
    entries = [reg.entry(n) for n in names]
    out: Path = args.dir
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"export folder {out} exists and is not empty; pass a new or empty folder")
    if args.repo is not None:
        if args.repo.count("/") != 1:
            raise ValueError(f"--repo must be OWNER/REPO (a Hub model repo), got {args.repo!r}")
        parse_hub_url(f"hf://{args.repo}/x@{args.revision}")  # ValueError naming the allowed characters
    sources = [reg.path(n) for n in names]  # verified local files (downloads if needed)
    out.mkdir(parents=True, exist_ok=True)
    exported = []
    for e, src in zip(entries, sources):
        shutil.copyfile(src, out / e.file)
        meta = reg.shipped_dir / f"{e.name}.train.json"
        if meta.is_file():
            shutil.copyfile(meta, out / meta.name)
        d = e.to_dict()
        if args.repo is not None:
            hub = f"hf://{args.repo}/{e.file}@{args.revision}"
            d["urls"] = [hub] + [u for u in d["urls"] if u != hub]
        exported.append(d)
    (out / "manifest.json").write_text(json.dumps({"format": MANIFEST_FORMAT, "checkpoints": exported}, indent=2) + "\n")
    card = [_hub_front_matter(entries)] + [_facts(reg, e) + "\n" for e in entries] + [_card_text()]
    (out / "README.md").write_text("\n".join(card))
    # the exported folder must verify on its own: its manifest against its files
    from checkpoints.resolution import Registry

    check = Registry(manifest_path=out / "manifest.json", cache_dir=out / ".no-cache")
    bad = [e.name for e in check.manifest().entries if not check.check(e, "shipped").ok]
    if bad:
        raise RuntimeError(f"exported {out} does not verify for {bad}")
    print(f"wrote {out}: {', '.join(e.file for e in entries)}, manifest.json (the entries"
          f"{' with hf://' + args.repo + '/...@' + args.revision if args.repo else ''}), README.md (model card)")
    if args.repo:
        print(f"upload: hf upload {args.repo} {out} . ; then pin the commit: set the entries' @{args.revision} to the "
              f"commit hash the upload printed")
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
    Command("checkpoints", "info", "the manifest facts of a checkpoint and its model card (checkpoints/MODEL_CARD.md)",
            _add_info, _run_info),
    Command("checkpoints", "export", "write a folder ready to upload to a Hub repo: weights, manifest entries, model card",
            _add_export, _run_export),
]
