"""``fabscan serve``: the scanner in a browser — device status, a live camera preview, the calibration wizard,
a scan whose cloud grows on the page, and the results (points, mesh, accuracy, downloads).

A thin layer over the same library calls as the commands: :mod:`fabscan.serve.flows` runs them as jobs
(:mod:`fabscan.serve.jobs`, one device job at a time) on the device of :mod:`fabscan.serve.device`, inside the
work folder of :mod:`fabscan.serve.workfolder`; :mod:`fabscan.serve.app` is the web app (FastAPI) and
:mod:`fabscan.serve.security` its door (token, hosts, origins, size limit). ``docs/serve.md`` describes it.
"""

from fabscan.serve.app import ServeConfig, create_app

__all__ = ["ServeConfig", "create_app"]
