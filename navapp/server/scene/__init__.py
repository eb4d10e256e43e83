"""The viser scene: ``view.SceneView`` and its parts (``bodies``, ``panels``,
``targets_panel``, ``calibration_panel``, ``clients``, ``camera_views``, ``ar`` and
``ar_views``, ``clicks``). Imports the service, never the front door."""
