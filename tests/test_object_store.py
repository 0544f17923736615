"""The check that an S3 store keeps concurrent Delta commits apart: the addresses its requests
go to (as deltalake addresses the store), and the check itself against a store that ignores
conditional writes (a loopback HTTP server that answers every PUT with 200, as moto 5.0.0 did).
The check against a store that honours them (moto's server) is in test_object_storage.py."""

from __future__ import annotations

import datetime as dt
import http.server
import sys
import threading

import pyarrow as pa
import pytest

from neucov import object_store, tables


def _sent_url(opts: dict[str, str], key: str = "p/_x/k") -> str:
    """The URL the probe's PUT goes to, caught before it is sent."""
    from botocore.awsrequest import AWSResponse

    class _Raw:
        def stream(self):
            return iter([b""])

    client = object_store.s3_client(
        {"AWS_ACCESS_KEY_ID": "AKIDEXAMPLE", "AWS_SECRET_ACCESS_KEY": "secret", **opts}
    )
    sent = []

    def catch(request, **_):
        sent.append((request.url, dict(request.headers)))
        return AWSResponse(request.url, 200, {}, _Raw())

    client.meta.events.register("before-send.s3.PutObject", catch)
    client.put_object(Bucket="bkt", Key=key, Body=b"neucov probe", IfNoneMatch="*")
    ((url, headers),) = sent
    text = {k: v.decode() if isinstance(v, bytes) else v for k, v in headers.items()}
    assert text["If-None-Match"] == "*"
    assert text["Authorization"].startswith("AWS4-HMAC-SHA256 Credential=AKIDEXAMPLE/")
    return url


def test_requests_are_addressed_as_deltalake_addresses_the_store():
    assert _sent_url({"AWS_ENDPOINT_URL": "http://h:9000"}) == "http://h:9000/bkt/p/_x/k"
    assert (
        _sent_url({"AWS_ENDPOINT_URL": "https://h", "AWS_VIRTUAL_HOSTED_STYLE_REQUEST": "true"})
        == "https://bkt.h/p/_x/k"
    )
    assert (
        _sent_url({"AWS_REGION": "eu-west-1"}, "a b")
        == "https://bkt.s3.eu-west-1.amazonaws.com/a%20b"
    )
    assert object_store.split_s3("s3://bkt/some/prefix/") == ("bkt", "some/prefix")


def test_without_botocore_an_s3_store_is_refused_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "botocore", None)
    monkeypatch.setitem(sys.modules, "botocore.session", None)
    with pytest.raises(object_store.StoreNotAtomicError, match=r"neucov\[s3\]"):
        object_store.s3_client({"AWS_ACCESS_KEY_ID": "a", "AWS_SECRET_ACCESS_KEY": "b"})


class _Store(http.server.BaseHTTPRequestHandler):
    """An S3 lookalike: every PUT and DELETE succeeds, If-None-Match or not; records requests."""

    seen: list[tuple[str, str, dict[str, str]]] = []
    honour = False
    objects: set[str] = set()

    def _answer(self, code: int) -> None:
        self.send_response(code)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def do_PUT(self):  # noqa: N802 (the http.server API)
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.seen.append(("PUT", self.path, dict(self.headers)))
        exists = self.path in self.objects
        self.objects.add(self.path)
        self._answer(412 if self.honour and exists and self.headers.get("If-None-Match") else 200)

    def do_DELETE(self):  # noqa: N802
        self.seen.append(("DELETE", self.path, dict(self.headers)))
        self.objects.discard(self.path)
        self._answer(204)

    def log_message(self, *args):
        pass


@pytest.fixture
def fake_store(monkeypatch):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Store)
    _Store.seen, _Store.objects, _Store.honour = [], set(), False
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    endpoint = f"http://127.0.0.1:{server.server_address[1]}"
    for k, v in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": endpoint,
    }.items():
        monkeypatch.setenv(k, v)
    try:
        yield _Store
    finally:
        server.shutdown()
        object_store._checked.discard((endpoint, "bkt"))


def failure_row(frame: int = 3) -> pa.Table:
    row = {
        "frame": frame,
        "stage": "icp",
        "error": "DataError",
        "message": "m",
        "engine": "fast",
        "config_hash": "c",
        "created_at": dt.datetime.now(dt.UTC),
    }
    return tables.to_table("failures", [row], sequence="00")


def test_a_store_that_ignores_conditional_writes_is_refused_before_any_row(fake_store):
    with pytest.raises(tables.TableWriteError, match="ignores conditional writes") as err:
        tables.check_writable("s3://bkt/neucov/failures")
    assert "s3://bkt/neucov/failures" in str(err.value) and "412" in str(err.value)
    # Only the probe was sent: two creations with the header, then its removal.
    assert [m for m, _, _ in fake_store.seen] == ["PUT", "PUT", "DELETE"]
    paths = {p for _, p, _ in fake_store.seen}
    assert len(paths) == 1 and paths.pop().startswith("/bkt/neucov/failures/_neucov_probe/")
    assert all(h.get("If-None-Match") == "*" for m, _, h in fake_store.seen if m == "PUT")
    assert all(h["Authorization"].startswith("AWS4-HMAC-SHA256 ") for _, _, h in fake_store.seen)
    assert not fake_store.objects  # the probe did not stay behind

    # The library path refuses too, with no data file or log entry sent.
    fake_store.seen.clear()
    with pytest.raises(tables.TableWriteError, match="ignores conditional writes"):
        tables.write("s3://bkt/neucov/failures", "failures", failure_row())
    assert fake_store.seen and all("/_neucov_probe/" in p for _, p, _ in fake_store.seen)


def test_a_store_that_honours_them_is_checked_once_per_process(fake_store):
    fake_store.honour = True
    tables.check_writable("s3://bkt/neucov/trials")
    tables.check_writable("s3://bkt/neucov/covariances")
    assert [m for m, _, _ in fake_store.seen] == ["PUT", "PUT", "DELETE"]
    assert not fake_store.objects


def test_without_credentials_the_check_is_skipped_with_a_warning(fake_store, monkeypatch, caplog):
    monkeypatch.delenv("AWS_ACCESS_KEY_ID")
    with caplog.at_level("WARNING", logger="neucov.object_store"):
        object_store.require_atomic_commits("s3://bkt/neucov/trials")
    assert "cannot check that s3://bkt honours conditional writes" in caplog.text
    assert fake_store.seen == []


def test_local_roots_are_not_probed(tmp_path):
    object_store.require_atomic_commits(tmp_path)
    assert object_store.storage_options(tmp_path) is None
