"""``sril verify``: check a dataset's files against its metadata (sizes, shapes, checksums)."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "verify", help="check a demo dataset (file sizes and checksums)",
        description="Check a dataset folder: meta.json (against its own checksum; its task must be a known one, "
        "whose sizes the data has), every storage file's size against its recorded shape and dtype, and its "
        "recorded blake2b checksum. Exits non-zero naming the first bad file.",
    )
    p.add_argument("data", nargs="+", help="dataset directories")
    p.add_argument("--no-checksums", action="store_true", help="check the sizes only (fast)")
    p.set_defaults(func=run)


def run(args) -> int:
    from sril_trl.data import verify_dataset

    for path in args.data:
        report = verify_dataset(path, checksums=not args.no_checksums, known_task=True)
        note = {"ok": "checksums ok", "skipped": "checksums not checked",
                "not recorded": "no checksums recorded (older dataset): sizes checked only"}[report["checksums"]]
        if report["meta"] == "not recorded" and report["checksums"] == "ok":
            note += " (meta.json itself has no checksum: older dataset)"
        print(f"{path}: ok, {report['episodes']} episodes, {report['steps']} steps, {report['files']} files "
              f"({report['bytes']} bytes); {note}")
    return 0
