"""A sweep's ``storage``: a folder, or a URI of any file system pyarrow opens (what Ray Tune's storage accepts).

A URI has a scheme (``s3://bucket/prefix``, ``gs://bucket/prefix``, ``file:///abs/path``) and may carry pyarrow's
query parameters (``s3://bucket/prefix?endpoint_override=127.0.0.1:9000&scheme=http``). It is checked up front
(:func:`uri_problem`: ``pyarrow.fs.FileSystem.from_uri`` must accept it and it must name a bucket or folder); no
credentials may be written into it (they would end up in MLflow tags, reports and Tune's experiment state): the
file system reads them from the environment (``AWS_ACCESS_KEY_ID`` ...), which the sweep passes on to the trials
(:data:`STORAGE_CREDENTIAL_VARS`). Only :func:`uri_problem` and :func:`open_uri` import pyarrow.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit, urlunsplit

#: ``scheme://`` at the start of a ``storage`` value makes it a URI; anything else is a folder path.
_URI_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
#: Query parameters that would put a secret into the URI (pyarrow's S3 URIs accept some of them).
_SECRET_QUERY_KEYS = ("access_key", "secret_key", "session_token")
#: The object-store client variables a trial on another node needs (passed through the job's ``runtime_env``).
STORAGE_CREDENTIAL_VARS = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_DEFAULT_REGION",
                           "AWS_REGION", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_CA_BUNDLE",
                           "GOOGLE_APPLICATION_CREDENTIALS")

Storage = Path | str  # a folder, or a URI (a str)


def is_uri(text: str) -> bool:
    """True when ``text`` starts with a URI scheme (``s3://``, ``gs://``, ``file://`` ...)."""
    return bool(_URI_RE.match(text))


def uri_problem(uri: str) -> str | None:
    """None when pyarrow opens ``uri`` as a file system with a non-empty path and it carries no credentials; else
    what is wrong with it, and the fix. (For ``s3://`` without ``region`` / ``endpoint_override`` pyarrow asks
    AWS for the bucket's region here.)"""
    parts = urlsplit(uri)
    if "@" in parts.netloc or any(key in _SECRET_QUERY_KEYS for key, _ in parse_qsl(parts.query)):
        return (f"{uri!r} carries credentials; remove them from the URI and set them in the environment "
                "(AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, GOOGLE_APPLICATION_CREDENTIALS), which the sweep passes "
                "on to its trials")
    import pyarrow
    import pyarrow.fs

    try:
        _, path = pyarrow.fs.FileSystem.from_uri(uri)
    except (pyarrow.ArrowException, OSError, ValueError, TypeError) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        return (f"pyarrow cannot open {uri!r} as a file system ({reason}); give a folder path or a URI "
                "pyarrow.fs.FileSystem.from_uri accepts, e.g. s3://bucket/prefix, "
                "s3://bucket/prefix?endpoint_override=host:port&scheme=http, gs://bucket/prefix, file:///abs/path")
    if not path.strip("/"):
        return f"{uri!r} names no bucket or folder; add one, e.g. s3://bucket/prefix"
    return None


def open_uri(uri: str) -> tuple[Any, str]:
    """``(pyarrow.fs.FileSystem, path in it)`` of ``uri`` (checked by :func:`uri_problem` when the sweep was read);
    the path without a trailing ``/``."""
    import pyarrow.fs

    filesystem, path = pyarrow.fs.FileSystem.from_uri(uri)
    return filesystem, path.rstrip("/") or path


def tune_location(location: Storage) -> tuple[str, Any]:
    """``(path, storage_filesystem)`` of ``location`` as Ray Tune takes them (``RunConfig``, ``Tuner.restore``): the
    folder and None, or the path in the URI's pyarrow file system and that file system (it carries the URI's query
    parameters, e.g. the endpoint)."""
    if isinstance(location, Path):
        return str(location), None
    filesystem, path = open_uri(location)
    return path, filesystem


def child(storage: Storage, name: str) -> Storage:
    """``storage / name``: a folder's subfolder, or the URI with ``/name`` added to its path (query kept)."""
    if isinstance(storage, Path):
        return storage / name
    parts = urlsplit(storage)
    return urlunsplit(parts._replace(path=f"{parts.path.rstrip('/')}/{name}"))


def suffixed(storage: Storage, suffix: str) -> Storage:
    """``storage`` with ``suffix`` appended to its last path component (``runs/sigma`` → ``runs/sigma-smoke``,
    ``s3://b/sigma?x=1`` → ``s3://b/sigma-smoke?x=1``). A URI without a path (``s3://bucket``) gets a folder
    named after the suffix (``s3://bucket/smoke``) instead of another bucket."""
    if isinstance(storage, Path):
        return storage.with_name(storage.name + suffix)
    parts = urlsplit(storage)
    path = parts.path.rstrip("/")
    path = f"{path}{suffix}" if path else f"/{suffix.lstrip('-_.') or 'smoke'}"
    return urlunsplit(parts._replace(path=path))


def is_folder(location: Storage) -> bool:
    """Whether the folder ``location`` (a path, or a URI: in its file system) exists."""
    if isinstance(location, Path):
        return location.is_dir()
    import pyarrow.fs

    filesystem, path = open_uri(location)
    return filesystem.get_file_info(path).type == pyarrow.fs.FileType.Directory


def delete_tree(location: Storage) -> bool:
    """Delete the folder ``location`` (a path or a URI) with everything in it; False when there was none."""
    if not is_folder(location):
        return False
    if isinstance(location, Path):
        shutil.rmtree(location)
    else:
        filesystem, path = open_uri(location)
        filesystem.delete_dir(path)
    return True
