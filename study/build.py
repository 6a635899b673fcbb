"""``evalkit study build RUN``: the design, its manifest and every page, written into ``study/``.
Deterministic (seeded), so a rebuild rewrites the same files; once HITs are published, a build that
would change the manifest is refused unless forced (the answers coming back name its comparison ids).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from evalkit.errors import EvalkitError
from evalkit.io import atomic_write
from evalkit.run import RunFolder
from study.config import StudyConfig, load_study_config
from study.design import MANIFEST_COLUMNS, build_design, file_hash, write_manifest
from study.pages import media_paths, write_pages

DESIGN_SCHEMA = "evalkit.study-design/1"
PUBLISHED = "published.csv"


def manifest_path(run: RunFolder) -> Path:
    return run.study_dir / "manifest.csv"


def design_json_path(run: RunFolder) -> Path:
    return run.study_dir / "design.json"


def build_study(run: RunFolder, cfg: StudyConfig | None = None, *, force: bool = False,
                allow_missing_media: bool = False) -> dict[str, Any]:  # fmt: skip
    """Build the study of ``run``; returns the summary also stored in ``design.json``."""
    cfg = cfg or load_study_config(run.config_path)
    design = build_design(run, cfg)
    missing = [p for p in media_paths(run, design) if not p.exists()]
    if missing and not allow_missing_media:
        raise EvalkitError(f"{missing[0]}: missing ({len(missing)} of the study's videos are); "
                           f"run `evalkit render {run.root}` first")  # fmt: skip
    manifest = manifest_path(run)
    if (run.study_dir / PUBLISHED).exists() and manifest.exists() and not force:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            fresh = write_manifest(Path(tmp) / "manifest.csv", design.comparisons)
            if fresh.read_bytes() != manifest.read_bytes():
                raise EvalkitError(f"{run.study_dir / PUBLISHED}: HITs of this study are published and the new "
                                   f"design differs from {manifest}; use --force to rebuild anyway")  # fmt: skip
    run.study_dir.mkdir(parents=True, exist_ok=True)
    pages = write_pages(run, design, cfg)
    write_manifest(manifest, design.comparisons)
    n_pairs = len({c.pair_id for c in design.comparisons if not c.sentinel})
    summary = {
        "schema": DESIGN_SCHEMA,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "parameters": cfg.as_dict() | {"sentinels": design.sentinels},
        "seed": cfg.seed,
        "sets": design.sets,
        "methods": design.methods,
        "hits": len(design.hit_ids),
        "pairs": n_pairs,
        "comparisons": len(design.comparisons),
        "comparisons_per_hit": {h: len(design.hit(h)) for h in design.hit_ids},
        "assignments": len(design.hit_ids) * cfg.workers,
        "missing_media": len(missing),
        "inputs": {"sets.csv": file_hash(run.sets_csv)},
        "manifest_columns": list(MANIFEST_COLUMNS),
        "pages": pages,
    }
    with atomic_write(design_json_path(run)) as fh:
        json.dump(summary, fh, indent=2)
        fh.write("\n")
    return summary


def load_design_json(path: Path) -> dict[str, Any]:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise EvalkitError(f"{path}: no such file (written by `evalkit study build`)") from None
    except json.JSONDecodeError as exc:
        raise EvalkitError(f"{path}:{exc.lineno}: not JSON ({exc.msg})") from None
    if data.get("schema") != DESIGN_SCHEMA:
        raise EvalkitError(f"{path}: schema: expected {DESIGN_SCHEMA!r}, got {data.get('schema')!r}")
    return data
