"""progvalve service: the FastAPI backend of docs/service/api.md, §HTTP API.

Stores flow maps and run results in an embedded SQLite file, runs simulations in a process
pool, streams live estimates over SSE and sweeps run-config fields as batches. Build the app
with :func:`progvalve_server.main.create_app`; ``progvalve serve`` runs it under uvicorn.
"""
