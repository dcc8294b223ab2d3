"""The stage table as people and tools read it: the `artifacts` section of `data_manifest.yaml`, generated from the
table (`totalcapture stages --write-manifest`), and the rows `totalcapture stages` prints.

The table in `totalcapture.pipeline.stages` is the one source: the manifest's `artifacts` are written from it, and
`tests/pipeline/engine/test_catalog.py` fails when the committed file differs. The manifest's `assets` section is
hand-kept (the bundled model files and their checksums) and carried over unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path

from totalcapture.pipeline.engine.graph import Stage
from totalcapture.schemas.config import PipelineConfig

HEADER = """\
# The catalog: every array the pipeline writes, and every bundled asset.
# `artifacts` is GENERATED from the stage table (totalcapture/pipeline/stages/__init__.py): do not edit it here; edit
# the stage's declaration and run `totalcapture stages --write-manifest` (tests/pipeline/engine/test_catalog.py
# checks that they agree). `assets` below is kept by hand.
# dims: named dims. A per-frame stage's arrays start with `frame` (the chunk axis); a reduction's arrays have dims of
# their own (e.g. [component, vertex, xyz], [sequence, param]) and no frame axis. chunks: -1 = whole dim;
# compressor: zstd | blosc | none. Every stage instance also holds `_status` int8, `_error` str and `_stamp` str over
# `frame` (over `task`, length 1, for a reduction) and the coordinate `frame`, written by the store itself.
"""


def artifacts_yaml(stages: list[Stage]) -> str:
    """The `artifacts:` section: stage -> array -> dims, dtype, chunks, compressor, description (flat, no anchors)."""
    lines = ["artifacts:"]
    for s in stages:
        lines.append(f"  {s.name}:")
        for name, d in s.outputs.items():
            lines += [
                f"    {name}:",
                f"      dims: [{', '.join(d.dims)}]",
                f"      dtype: {d.dtype}",
                f"      chunks: [{', '.join(str(c) for c in d.chunks)}]",
                f"      compressor: {d.compressor}",
                f"      description: {json.dumps(d.description, ensure_ascii=False)}",
            ]
    return "\n".join(lines) + "\n"


def manifest_text(stages: list[Stage], current: str) -> str:
    """The whole `data_manifest.yaml`: the generated header and artifacts, then the `assets:` section of `current`
    (the file as it is) unchanged."""
    start = current.find("\nassets:")
    if start < 0:
        raise ValueError("data_manifest.yaml has no top-level `assets:` section to keep")
    return HEADER + artifacts_yaml(stages) + current[start:]


def write_manifest(stages: list[Stage], path: Path) -> bool:
    """Rewrite `path` from the table; True if it changed."""
    old = path.read_text(encoding="utf-8")
    new = manifest_text(stages, old)
    if new != old:
        path.write_text(new, encoding="utf-8")
    return new != old


def block_text(stage: Stage, config: PipelineConfig) -> str:
    """Frames per block as the engine would use for a long sequence (the stage's own setting, or the engine's
    override), '-' for a reduction."""
    if stage.kind != "frame":
        return "-"
    if stage.block_of is not None:
        return f"{stage.block_of(getattr(config, stage.config_section))} (own setting)"
    return str(config.engine.block_frames.get(stage.name, stage.block))


def table_rows(stages: list[Stage], config: PipelineConfig | None = None) -> list[dict]:
    """One row per stage, in table order: name, kind, version, config section, block, inputs (argument -> source,
    with stencil offsets), outputs (name -> dims, dtype), description."""
    config = config or PipelineConfig()
    rows = []
    for s in stages:
        kind = s.kind if s.kind == "frame" else f"reduction over {s.over}"
        inputs = {
            arg: inp.source + (f" {list(inp.offsets)}" if inp.offsets != (0,) else "") + (" (optional)" * inp.optional)
            for arg, inp in s.inputs.items()
        }
        outputs = {name: f"({', '.join(d.dims)}) {d.dtype}" for name, d in s.outputs.items()}
        rows.append(
            {
                "name": s.name,
                "kind": kind,
                "version": s.version,
                "config": s.config_section,
                "block": block_text(s, config),
                "inputs": inputs,
                "outputs": outputs,
                "description": s.description,
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows as text: a header line per stage, then its inputs and outputs indented."""
    out = []
    for r in rows:
        out.append(f"{r['name']}  [{r['kind']}, config: {r['config']}, block: {r['block']}, version {r['version']}]")
        if r["description"]:
            out.append(f"    {r['description']}")
        for arg, src in r["inputs"].items():
            out.append(f"    in   {arg:<16} <- {src}")
        for name, spec in r["outputs"].items():
            out.append(f"    out  {name:<24} {spec}")
        out.append("")
    return "\n".join(out)
