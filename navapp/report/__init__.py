"""Reports as files: ``document`` (report.html, report.json and the PNGs from one model)
and ``plots`` (matplotlib, off-screen). Used by ``navapp bench paper``, ``navapp qa``,
and the ``--report DIR`` of ``navapp calibrate intrinsics`` and ``navapp register``."""
