"""The coil the 3D view draws is the rig's: a tag quad wherever rig.json puts each tag,
a mount under each tag away from the post (issue 14: the view drew the one-tag coil)."""

from __future__ import annotations

import numpy as np
import pytest

from navapp.coilmesh import MULTI_TAG_COIL, CoilSpec, coil_for_tags, figure8_coil
from navapp.geometry import make_T, so3_exp, tag_corners_tag, transform_points


def _measured_multitag() -> list[tuple[int, float, np.ndarray]]:
    """The multi-tag coil's tags with the wing stickers off their design pose by a few mm
    and degrees, as a hand-made mount that ``calibrate layout`` measured would be."""
    _, design = figure8_coil(MULTI_TAG_COIL)
    out = []
    for k, t in enumerate(design):
        T = t.T_coil_tag
        if k > 0:
            off = make_T(so3_exp(np.radians([3.0, -2.0, 5.0 * k])), [0.003, -0.002 * k, 0.001])
            T = T @ off
        out.append((t.id, t.size_m, T))
    return out


def test_tag_quads_and_mounts_sit_where_the_rig_puts_the_tags() -> None:
    tags = _measured_multitag()
    parts, quads = coil_for_tags(tags)
    by_name = {p.name: p for p in parts}
    assert [q.name for q in quads] == ["tag_4", "tag_7", "tag_8"]
    for (_, size_m, T), q in zip(tags, quads, strict=True):
        np.testing.assert_allclose(q.vertices, transform_points(T, tag_corners_tag(size_m)))
        assert np.allclose(q.face_normals, T[:3, 2])  # the printed face, out of the tag
    # the post tag is on the post's own plate; each wing tag gets a plate and a wedge of its own
    assert "tag_4_mount_wedge_top" not in by_name
    for tag_id, size_m, T in tags[1:]:
        plate = by_name[f"tag_{tag_id}_mount_wedge_top"]
        centre = plate.vertices.mean(axis=0)  # a box's 8 corners: its centre
        below = T[:3, 3] - centre  # from the plate's centre to the sticker: along its normal
        assert np.linalg.norm(np.cross(below, T[:3, 2])) < 1e-9 and below @ T[:3, 2] > 0
        # the plate is the tag with its white border: wider than the tag, in the tag's plane
        extent = (plate.vertices - centre) @ T[:3, :2]
        assert np.all(np.ptp(extent, axis=0) > size_m)
        wedge = by_name[f"tag_{tag_id}_mount_wedge"]
        assert wedge.vertices[:, 2].max() == pytest.approx(-MULTI_TAG_COIL.thickness_m)


def test_a_rig_with_the_post_tag_alone_draws_the_one_tag_coil() -> None:
    parts, design = figure8_coil(CoilSpec())
    drawn, quads = coil_for_tags([(t.id, t.size_m, t.T_coil_tag) for t in design])
    assert [p.name for p in drawn] == [p.name for p in parts]
    assert len(quads) == 1


def test_a_tag_off_the_post_gets_its_own_plate_and_no_empty_post_is_drawn() -> None:
    """A coil frame that ``calibrate coil-centre`` moved puts the tag 10 mm from the post's
    design pose: the tag is drawn on a plate of its own, and the post without its tag goes."""
    _, design = figure8_coil(CoilSpec())
    T = make_T(np.eye(3), [0.0, 0.0, 0.010]) @ design[0].T_coil_tag
    drawn, quads = coil_for_tags([(4, 0.030, T)])
    names = {p.name for p in drawn}
    assert "tag_4_mount_wedge_top" in names and not names & {"mount_plate", "mount_post"}
    np.testing.assert_allclose(quads[0].vertices, transform_points(T, tag_corners_tag(0.030)))


def test_the_3d_view_draws_the_rigs_wing_tags() -> None:
    """``BodyNodes`` on a real viser server with the ``paper-multitag`` rig: a node per
    coil tag, its quad at the rig's ``T_body_tag``, coloured like the head tags."""
    import asyncio

    from navapp.anatomy import Anatomy
    from navapp.server.scene.bodies import GREY, BodyNodes
    from navapp.server.service.app import NavApp
    from navapp.server.web.viser_seal import SealedViser
    from navapp.sim.live_source import SimLoopSource

    source = SimLoopSource("paper-multitag", 1, image_scale=0.25, loop_s=0.1)
    app = NavApp(source, Anatomy.load_template())
    sealed = SealedViser()
    try:
        nodes = BodyNodes(sealed.server, app)
        for tag in app.rig.bodies["coil"].tags:
            h = nodes.h[f"/coil/tags/{tag.id}"]
            corners = transform_points(tag.T_body_tag, tag_corners_tag(tag.size_m))
            np.testing.assert_allclose(np.asarray(h.vertices), corners, atol=1e-7)
            assert tuple(int(c) for c in h.color) == GREY
        assert {"/coil/model/tag_7_mount_wedge", "/coil/model/tag_8_mount_wedge"} <= set(nodes.h)
    finally:
        sealed.stop()
        asyncio.run(app.stop())
