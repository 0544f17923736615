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
request is signed here (AWS Signature Version 4, checked against botocore's signer in the tests)
so that the check needs no SDK beside deltalake.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import logging
import os
import socket
import threading
import urllib.error
import urllib.parse
import urllib.request
import uuid
from collections.abc import Mapping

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
    request cannot be signed here; the check is then skipped with a warning (deltalake may still
    find credentials of its own, an instance role for instance).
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
        url = object_url(opts, bucket, probe)
        first = _signed(opts, "PUT", url, b"neucov probe", {"If-None-Match": "*"})
        try:
            if first != 200:
                raise StoreNotAtomicError(
                    f"cannot check the object store at {root}: creating the probe object {url} "
                    f"answered HTTP {first}"
                )
            second = _signed(opts, "PUT", url, b"neucov probe", {"If-None-Match": "*"})
        finally:
            if first == 200:
                try:
                    _signed(opts, "DELETE", url, b"", {})
                except OSError as exc:  # a probe left behind is 12 bytes; the write goes on
                    log.warning("could not delete the probe object %s: %s", url, exc)
        if second not in (409, 412):
            raise StoreNotAtomicError(
                f"the object store at {root} ignores conditional writes: a second PUT of {url} "
                f"with 'If-None-Match: *' answered HTTP {second} instead of 412, so two writers "
                "committing the same table version at once would silently lose one commit's "
                "rows. Use a store that honours S3 conditional writes (AWS S3, MinIO, Cloudflare "
                "R2, Google Cloud Storage's S3 API) or a single writer on a local table root"
            )
        _checked.add(key)


def split_s3(uri: str) -> tuple[str, str]:
    """(bucket, key prefix without slashes at its ends) of an s3:// or s3a:// URI."""
    parsed = urllib.parse.urlparse(uri)
    return parsed.netloc, parsed.path.strip("/")


def object_url(opts: Mapping[str, str], bucket: str, key: str) -> str:
    """The URL of an object, addressed as deltalake addresses it: path style at a custom
    endpoint (unless AWS_VIRTUAL_HOSTED_STYLE_REQUEST is true), virtual-hosted at AWS."""
    quoted = urllib.parse.quote(key, safe="/-_.~")
    endpoint = opts.get("AWS_ENDPOINT_URL", "").rstrip("/")
    virtual = opts.get("AWS_VIRTUAL_HOSTED_STYLE_REQUEST", "").lower() == "true"
    if not endpoint:
        return f"https://{bucket}.s3.{opts.get('AWS_REGION', 'us-east-1')}.amazonaws.com/{quoted}"
    if virtual:
        scheme, rest = endpoint.split("://", 1)
        return f"{scheme}://{bucket}.{rest}/{quoted}"
    return f"{endpoint}/{bucket}/{quoted}"


def _signed(
    opts: Mapping[str, str], method: str, url: str, body: bytes, headers: Mapping[str, str]
) -> int:
    """Send one signed request; its HTTP status (OSError when the store cannot be reached)."""
    signed = sign_v4(
        method,
        url,
        headers,
        body,
        access_key=opts["AWS_ACCESS_KEY_ID"],
        secret_key=opts["AWS_SECRET_ACCESS_KEY"],
        region=opts.get("AWS_REGION", "us-east-1"),
        session_token=opts.get("AWS_SESSION_TOKEN"),
    )
    request = urllib.request.Request(url, data=body or None, method=method, headers=signed)
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return int(response.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def sign_v4(
    method: str,
    url: str,
    headers: Mapping[str, str],
    body: bytes,
    *,
    access_key: str,
    secret_key: str,
    region: str,
    session_token: str | None = None,
    now: dt.datetime | None = None,
    service: str = "s3",
) -> dict[str, str]:
    """The request's headers with AWS Signature Version 4 added (Authorization, X-Amz-Date,
    X-Amz-Content-SHA256, and X-Amz-Security-Token with a session token). Every header given
    is signed."""
    now = (now or dt.datetime.now(dt.UTC)).astimezone(dt.UTC)
    amz_date = now.strftime("%Y%m%dT%H%M%SZ")
    day = amz_date[:8]
    parsed = urllib.parse.urlsplit(url)
    out = dict(headers)
    out["X-Amz-Date"] = amz_date
    out["X-Amz-Content-SHA256"] = hashlib.sha256(body).hexdigest()
    if session_token:
        out["X-Amz-Security-Token"] = session_token
    canonical = {k.lower(): " ".join(str(v).split()) for k, v in out.items()}
    canonical["host"] = parsed.netloc
    names = sorted(canonical)
    query = "&".join(
        f"{urllib.parse.quote(k, safe='-_.~')}={urllib.parse.quote(v, safe='-_.~')}"
        for k, v in sorted(urllib.parse.parse_qsl(parsed.query, keep_blank_values=True))
    )
    request = "\n".join(
        [
            method,
            urllib.parse.quote(parsed.path or "/", safe="/-_.~%"),
            query,
            "".join(f"{n}:{canonical[n]}\n" for n in names),
            ";".join(names),
            out["X-Amz-Content-SHA256"],
        ]
    )
    scope = f"{day}/{region}/{service}/aws4_request"
    to_sign = "\n".join(
        ["AWS4-HMAC-SHA256", amz_date, scope, hashlib.sha256(request.encode()).hexdigest()]
    )
    key = ("AWS4" + secret_key).encode()
    for part in (day, region, service, "aws4_request"):
        key = hmac.new(key, part.encode(), hashlib.sha256).digest()
    signature = hmac.new(key, to_sign.encode(), hashlib.sha256).hexdigest()
    out["Authorization"] = (
        f"AWS4-HMAC-SHA256 Credential={access_key}/{scope}, "
        f"SignedHeaders={';'.join(names)}, Signature={signature}"
    )
    return out
