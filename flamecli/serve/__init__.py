"""``flame serve``: render jobs over HTTP (FastAPI on uvicorn, the optional extra ``[serve]``).

* :mod:`.db` keeps the jobs in SQLite (WAL) under ``--data``, claimed by workers with leases;
* :mod:`.worker` is a worker process: it claims a job and runs it as a ``flame`` subprocess;
* :mod:`.app` is the HTTP API and the page (``page/``), ``create_app(data_dir, ...)``.

Nothing here is imported by ``flame`` itself until ``flame serve`` runs.
"""
