"""`models show`: the raycast contact sheet is a real picture (body coverage, distinct part colours)."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.pipeline.build.model_show import PART_COLORS, contact_sheet, models_show_main
from totalcapture.pipeline.io import models as models_mod
from totalcapture.tasks.models import lbs
from totalcapture.tasks.viz.contact_sheet import fit_view, render_mesh


@pytest.fixture(scope="module")
def frankenstein():
    try:
        return models_mod.get_model("frankenstein")
    except FileNotFoundError as err:  # pragma: no cover - assets absent
        pytest.skip(f"bundled models missing: {err}")


def test_render_covers_a_plausible_fraction_with_distinct_part_colours(frankenstein):
    model, _ = frankenstein
    out = lbs.forward(model, model.default_params())
    view = fit_view(out.verts, [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], 120, 160)
    img = render_mesh(out.verts, model.faces, PART_COLORS[model.vertex_part], view)
    assert img.shape == (160, 120, 3) and img.dtype == np.uint8
    body = np.any(img < 250, axis=2)
    assert 0.05 < body.mean() < 0.6, f"body covers {body.mean():.2f} of the image"
    # hue-normalised colours: the body (grey), face (orange) and hands (blue / green) all appear
    px = img[body].astype(float)
    chroma = px / np.maximum(px.sum(1, keepdims=True), 1)
    target = PART_COLORS / PART_COLORS.sum(1, keepdims=True)
    nearest = np.argmin(np.linalg.norm(chroma[:, None] - target[None], axis=2), axis=1)
    counts = np.bincount(nearest, minlength=4)
    assert np.all(counts > 5), f"pixels per part colour {counts}"


def test_contact_sheet_and_cli_entry(frankenstein, tmp_path):
    model, fm = frankenstein
    sheet = contact_sheet(model, fm, panel=(90, 120))
    assert sheet.ndim == 3 and sheet.shape[1] >= 4 * 90 and sheet.std() > 20
    png = tmp_path / "sheet.png"
    assert models_show_main("body_only", str(png)) == 0
    assert png.stat().st_size > 10_000
    with pytest.raises(ValueError, match="expected a .png"):
        models_show_main("body_only", str(tmp_path / "sheet.jpg"))
