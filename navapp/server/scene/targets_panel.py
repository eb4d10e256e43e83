"""The Targets tab: the pending target (confirm, cancel), the active target (choose,
rename, delete, undo), its on-target limits, and a target from a 10-20 label.

Buttons run on viser's threads and hand over to the app's loop (``app.call_soon``);
refusals are shown to the client that pressed (``notify.guarded``).
"""

from __future__ import annotations

from typing import Any

from navapp.server.scene.notify import guarded, notify
from navapp.server.service.app import NavApp

LIMIT_FIELDS = ("distance_mm", "tilt_deg", "handle_deg", "gap_on_mm", "gap_off_mm")
UNDO_WORDS = {"target_deleted": "delete", "target_renamed": "rename"}  # else: limits edit


class TargetsPanel:
    """The Targets tab's controls, built into the tab open at construction."""

    def __init__(self, gui: Any, app: NavApp) -> None:
        self.app = app
        g = gui
        self.gui_pending = g.add_markdown("Click on the brain to propose a target there.")
        self.gui_pending_name = g.add_text("New target's name", "", visible=False)
        self.gui_confirm = g.add_button("Confirm target", color="green", visible=False)
        self.gui_confirm.on_click(
            lambda e: self.app.call_soon(self._confirm, self.gui_pending_name.value, e.client)
        )
        self.gui_cancel = g.add_button("Cancel", visible=False)
        self.gui_cancel.on_click(
            lambda e: self.app.call_soon(guarded, e.client, self.app.cancel_pending)
        )
        self.gui_active = g.add_dropdown("Active", options=("(none)",))
        self.gui_active.on_update(
            lambda e: self.app.call_soon(self._choose_active, e.target.value, e.client)
        )
        self.gui_name = g.add_text("Name", "")
        rename = g.add_button("Rename active")
        rename.on_click(lambda e: self.app.call_soon(self._rename, self.gui_name.value, e.client))
        delete = g.add_button("Delete active", color="red")
        delete.on_click(lambda e: self.app.call_soon(self._delete, e.client))
        self.gui_undo = g.add_button("Undo", disabled=True)
        self.gui_undo.on_click(lambda e: self.app.call_soon(self._undo, e.client))
        self._build_thresholds(g)
        self.gui_label = g.add_text("10-20 label", "C3")
        add = g.add_button("Add from label")
        add.on_click(lambda e: self.app.call_soon(self._add_label, self.gui_label.value, e.client))

    def _build_thresholds(self, g: Any) -> None:
        """The active target's on-target limits: enter/leave pairs, gap ranges, dwells."""
        fields = (
            ("distance_mm", "Distance (mm)", 0.1),
            ("tilt_deg", "Tilt (deg)", 0.5),
            ("handle_deg", "Twist (deg)", 0.5),
            ("gap_on_mm", "Gap to enter (mm)", 0.5),
            ("gap_off_mm", "Gap to leave (mm)", 0.5),
        )
        self.gui_thresholds: dict[str, Any] = {}
        with g.add_folder("On-target limits (active target)", expand_by_default=False):
            self.gui_thresholds_note = g.add_markdown("")
            for key, label, step in fields:
                first, second = ("min", "max") if key.startswith("gap") else ("enter", "leave")
                for i, part in enumerate((first, second)):
                    h = g.add_number(f"{label} {part}", 0.0, step=step)
                    self.gui_thresholds[f"{key}/{i}"] = h
            for key, label in (("dwell_on_s", "Hold to turn on (s)"),
                               ("dwell_off_s", "Hold to turn off (s)")):  # fmt: skip
                self.gui_thresholds[key] = g.add_number(label, 0.0, step=0.05)
            apply = g.add_button("Apply limits", color="green")
            apply.on_click(lambda e: self.app.call_soon(self._apply_thresholds, e.client))
            defaults = g.add_button("Use the default limits")
            defaults.on_click(lambda e: self.app.call_soon(self._default_thresholds, e.client))

    # ---- buttons (app loop) ---------------------------------------------------------------
    def _choose_active(self, value: str, client: Any) -> None:
        if client is None:  # viser echoes our own refresh (options/value set here): no choice
            return
        tid = value.split(":", 1)[0] if value != "(none)" else None
        if tid != self.app.active_id:
            guarded(client, self.app.set_active, tid)

    def _rename(self, name: str, client: Any) -> None:
        if self.app.active_id is None:
            notify(client, "Not done", "no active target", error=True)
            return
        guarded(client, self.app.rename_target, self.app.active_id, name)

    def _delete(self, client: Any) -> None:
        if self.app.active_id is None:
            notify(client, "Not done", "no active target", error=True)
            return
        tid = self.app.active_id
        name = self.app.targets[tid].name
        guarded(client, self.app.delete_target, tid)
        if tid not in self.app.targets:
            notify(client, "Target deleted", f"{name}: Undo brings it back")

    def _undo(self, client: Any) -> None:
        done = guarded(client, self.app.undo)
        if done:
            notify(client, "Undone", f"{UNDO_WORDS.get(done['undone'], 'limits edit')} of "
                   f"{self.app.targets[done['id']].name}")  # fmt: skip

    def _confirm(self, name: str, client: Any) -> None:
        tid = guarded(client, self.app.confirm_pending, name)
        if tid is not None:
            notify(client, "Target added", f"{self.app.targets[tid].name}: choose it under Active")

    def _apply_thresholds(self, client: Any) -> None:
        tid = self.app.active_id
        if tid is None:
            notify(client, "Not done", "no active target", error=True)
            return
        v = {k: float(h.value) for k, h in self.gui_thresholds.items()}
        patch: dict[str, Any] = {k: [v[f"{k}/0"], v[f"{k}/1"]] for k in LIMIT_FIELDS}
        patch |= {k: v[k] for k in ("dwell_on_s", "dwell_off_s")}
        guarded(client, self.app.set_thresholds, tid, patch)

    def _default_thresholds(self, client: Any) -> None:
        if self.app.active_id is not None:
            guarded(client, self.app.set_thresholds, self.app.active_id, None)

    def _add_label(self, label: str, client: Any) -> None:
        guarded(client, self.app.add_target_label, label)

    # ---- what the controls show (app loop) -----------------------------------------------
    def refresh_targets(self) -> None:
        opts = ["(none)"] + [f"{k}: {t.name}" for k, t in self.app.targets.items()]
        self.gui_active.options = tuple(opts)
        a = self.app.active_id
        self.gui_active.value = next((o for o in opts if o.startswith(f"{a}:")), "(none)")
        u = self.app.undo_json()
        self.gui_undo.disabled = u is None
        self.gui_undo.label = (
            "Undo" if u is None else f"Undo {UNDO_WORDS.get(u['kind'], 'limits edit')} of {u['id']}"
        )
        self.refresh_thresholds()

    def refresh_thresholds(self) -> None:
        """Show the limits the active target uses (its own or the defaults)."""
        t = self.app.targets.get(self.app.active_id) if self.app.active_id else None
        th = self.app.thresholds_for(t).to_json()
        for key, h in self.gui_thresholds.items():
            name, _, i = key.partition("/")
            h.value = th[name][int(i)] if i else th[name]
            h.disabled = t is None
        own = "its own limits" if t is not None and t.thresholds is not None else "the defaults"
        self.gui_thresholds_note.content = "no active target" if t is None else f"uses {own}"

    def refresh_pending(self) -> None:
        p = self.app.pending
        for h in (self.gui_pending_name, self.gui_confirm, self.gui_cancel):
            h.visible = p is not None
        if p is None:
            self.gui_pending.content = "Click on the brain to propose a target there."
            return
        x, y, z = (1e3 * p.target.point_mri).round(1)
        near = p.near or "-"
        self.gui_pending.content = (
            f"**Pending target** (not yet added): MRI ({x:g}, {y:g}, {z:g}) mm, nearest "
            f"10-10 position **{near}**. Confirm it with a name, cancel it, or click again."
        )
        self.gui_pending_name.value = p.target.name
