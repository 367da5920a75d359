"""The API's routes, one `APIRouter` per concern, included by `service.app.create_app`.

- `health`: /healthz, /readyz, /metrics (ops)
- `uploads`: /v1/uploads (a file sent before the job that names it)
- `jobs`: /v1/jobs (submit, list, status, cancel, delete)
- `results`: /v1/jobs/{id}/labels, /result, /instances, /metrics
- `service.console`: the web console at / and the picture routes it uses
"""
