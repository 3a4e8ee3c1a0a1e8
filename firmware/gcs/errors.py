"""The ground-station link's error: one line that names the key, URL or file at fault."""


class GcsError(Exception):
    """Bad [gcs] settings (URL, key file, param file) or an endpoint that cannot be opened."""
