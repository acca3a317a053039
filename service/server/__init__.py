"""patchflow.service.server: the REST trigger (`patchflow serve`). `api` builds the FastAPI app
around `routes` (the router: request checks, path confinement, answer bodies), `settings` holds
the server's `ServerSettings`, `jobs_db` the persistent SQLite job table, `executor` the bounded
pool of `job_worker` processes (each keeps one Ray connection warm and runs jobs through
`patchflow.service.job.runner`), and `s3_prefixes` the S3 prefixes a server accepts. It runs
jobs only through the job wing; nothing of the job wing imports it."""
