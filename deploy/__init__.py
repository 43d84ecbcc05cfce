"""Deploy: evaluation service, nightly job, export and inference (later issues)."""
