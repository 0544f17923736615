"""Object storage: the options deltalake takes, and a check that the store makes commits atomic.

Delta's optimistic concurrency on S3 rests on one primitive: the log entry of version N is
created with ``If-None-Match: *``, so when two writers race for version N the second one's PUT
fails (HTTP 412), it re-reads the log, checks for conflicts and retries as N+1. A store that
ignores the header lets both PUTs succeed; the later file replaces the earlier, and the rows of
the earlier commit vanish from the table with no error. Measured: eight writers appending at the
same moment to a moto 5.0.0 server (which ignores the header on PUT) left 3 of 9 rows, silently;
moto 5.2.5 kept all 9. Some S3-compatible servers behave like that old moto.

So before its first write to a bucket, a process creates a probe object twice with the header
and refuses the store (:class:`neucov.tables.TableWriteError`) when the second PUT succeeds. The
requests go through botocore's S3 client (the ``s3`` extra: ``pip install 'neucov[s3]'``), with
the credentials and endpoint deltalake is given.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import urllib.parse
import uuid

log = logging.getLogger(__name__)

#: The environment variables passed to deltalake (credentials never live in the catalog).
AWS_VARIABLES = (
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_REGION",
    "AWS_ENDPOINT_URL",
    "AWS_VIRTUAL_HOSTED_STYLE_REQUEST",
)

#: Where probe objects go, under the table's prefix (Delta ignores paths starting with "_").
PROBE_FOLDER = "_neucov_probe"

_checked: set[tuple[str, str]] = set()
_checked_lock = threading.Lock()


def is_s3(root: object) -> bool:
    return str(root).startswith(("s3://", "s3a://"))


def storage_options(root: object) -> dict[str, str] | None:
    """Object-store options from the environment, None for a local root.

    S3: the usual AWS_* variables; AWS_ENDPOINT_URL for an S3-compatible server (http allowed
    when the endpoint is http). Concurrent writers rely on the store's conditional writes, which
    :func:`require_atomic_commits` verifies.
    """
    if not is_s3(root):
        return None
    opts = {k: os.environ[k] for k in AWS_VARIABLES if os.environ.get(k)}
    opts.setdefault("AWS_REGION", os.environ.get("AWS_DEFAULT_REGION", "us-east-1"))
    if opts.get("AWS_ENDPOINT_URL", "").startswith("http://"):
        opts["AWS_ALLOW_HTTP"] = "true"
    opts["conditional_put"] = "etag"
    return opts


class StoreNotAtomicError(RuntimeError):
    """The object store cannot serialise commits (it ignores conditional writes)."""


def require_atomic_commits(root: object) -> None:
    """Raise StoreNotAtomicError when the S3 store at root ignores ``If-None-Match: *`` on PUT.

    Checked once per process and (endpoint, bucket). Without credentials in the environment the
    check is skipped with a warning (deltalake may still find credentials of its own, an instance
    role for instance). Without botocore (the ``s3`` extra) the store is refused: its commits
    could not be checked.
    """
    if not is_s3(root):
        return
    opts = storage_options(root) or {}
    bucket, prefix = split_s3(str(root))
    endpoint = opts.get("AWS_ENDPOINT_URL", "")
    key = (endpoint, bucket)
    with _checked_lock:
        if key in _checked:
            return
        if not (opts.get("AWS_ACCESS_KEY_ID") and opts.get("AWS_SECRET_ACCESS_KEY")):
            log.warning(
                "cannot check that s3://%s honours conditional writes (no AWS_ACCESS_KEY_ID and "
                "AWS_SECRET_ACCESS_KEY in the environment); concurrent writers there are safe "
                "only if it does",
                bucket,
            )
            _checked.add(key)
            return
        probe = "/".join(
            p
            for p in (
                prefix,
                PROBE_FOLDER,
                f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex}",
            )
            if p
        )
        client = s3_client(opts)
        where = f"s3://{bucket}/{probe}" + (f" at {endpoint}" if endpoint else "")
        first = _put_if_absent(client, bucket, probe)
        try:
            if first != 200:
                raise StoreNotAtomicError(
                    f"cannot check the object store at {root}: creating the probe object "
                    f"{where} answered HTTP {first}"
                )
            second = _put_if_absent(client, bucket, probe)
        finally:
            if first == 200:
                try:
                    client.delete_object(Bucket=bucket, Key=probe)
                except Exception as exc:  # a probe left behind is 12 bytes; the write goes on
                    log.warning("could not delete the probe object %s: %s", where, exc)
        if second not in (409, 412):
            raise StoreNotAtomicError(
                f"the object store at {root} ignores conditional writes: a second PUT of "
                f"{where} with 'If-None-Match: *' answered HTTP {second} instead of 412, so two "
                "writers committing the same table version at once would silently lose one "
                "commit's rows. Use a store that honours S3 conditional writes (AWS S3, MinIO, "
                "Cloudflare R2, Google Cloud Storage's S3 API) or a single writer on a local "
                "table root"
            )
        _checked.add(key)


def split_s3(uri: str) -> tuple[str, str]:
    """(bucket, key prefix without slashes at its ends) of an s3:// or s3a:// URI."""
    parsed = urllib.parse.urlparse(uri)
    return parsed.netloc, parsed.path.strip("/")


def s3_client(opts: dict[str, str]):
    """A botocore S3 client for the options deltalake gets (:func:`storage_options`): the same
    credentials, region and endpoint, addressed as deltalake addresses the store (path style at
    a custom endpoint unless AWS_VIRTUAL_HOSTED_STYLE_REQUEST is true, virtual-hosted at AWS).
    No retries: a probe answer is the store's, not a retry's. Checksums only where S3 requires
    them (S3-compatible servers reject the newer default ones)."""
    try:
        import botocore.session
        from botocore.config import Config
    except ImportError:
        raise StoreNotAtomicError(
            "checking that an S3 store commits atomically needs botocore: pip install 'neucov[s3]'"
        ) from None
    endpoint = opts.get("AWS_ENDPOINT_URL") or None
    virtual = opts.get("AWS_VIRTUAL_HOSTED_STYLE_REQUEST", "").lower() == "true"
    config = Config(
        s3={"addressing_style": "virtual" if virtual or not endpoint else "path"},
        retries={"total_max_attempts": 1},
        connect_timeout=10,
        read_timeout=30,
        request_checksum_calculation="when_required",
        response_checksum_validation="when_required",
    )
    return botocore.session.Session().create_client(
        "s3",
        region_name=opts.get("AWS_REGION", "us-east-1"),
        endpoint_url=endpoint,
        aws_access_key_id=opts["AWS_ACCESS_KEY_ID"],
        aws_secret_access_key=opts["AWS_SECRET_ACCESS_KEY"],
        aws_session_token=opts.get("AWS_SESSION_TOKEN") or None,
        config=config,
    )


def _put_if_absent(client, bucket: str, key: str) -> int:
    """PUT a 12-byte object with ``If-None-Match: *``: the HTTP status the store answered
    (OSError when it cannot be reached)."""
    from botocore.exceptions import BotoCoreError, ClientError

    try:
        response = client.put_object(Bucket=bucket, Key=key, Body=b"neucov probe", IfNoneMatch="*")
    except ClientError as exc:
        return int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
    except BotoCoreError as exc:  # connection refused, timeout, bad endpoint
        raise OSError(f"cannot reach the object store for s3://{bucket}: {exc}") from exc
    return int(response["ResponseMetadata"]["HTTPStatusCode"])
