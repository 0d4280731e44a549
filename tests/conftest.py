"""Shared fixtures: the real data folder and a real S3 endpoint (moto server on loopback)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
S3_KEY = "testing"
S3_SECRET = "testing"
S3_REGION = "us-east-1"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's real data folder (../shared/data); the test skips when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(scope="session")
def s3_server() -> Iterator[str]:
    """A moto S3 server on 127.0.0.1 (a free port); yields its endpoint URL."""
    server_module = pytest.importorskip("moto.server")
    # botocore must not route loopback traffic through a proxy, and needs some credentials.
    no_proxy = os.environ.get("NO_PROXY", "")
    os.environ["NO_PROXY"] = ",".join(filter(None, [no_proxy, "127.0.0.1", "localhost"]))
    os.environ.setdefault("AWS_ACCESS_KEY_ID", S3_KEY)
    os.environ.setdefault("AWS_SECRET_ACCESS_KEY", S3_SECRET)
    os.environ.setdefault("AWS_DEFAULT_REGION", S3_REGION)
    server = server_module.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield f"http://{host}:{port}"
    finally:
        server.stop()


@pytest.fixture(scope="session")
def s3_storage_options(s3_server: str) -> dict:
    """fsspec ``storage_options`` for ``s3://`` URLs served by :func:`s3_server`."""
    return {
        "anon": False,
        "key": S3_KEY,
        "secret": S3_SECRET,
        # No region_name here: s3fs would send it as a LocationConstraint, which S3 rejects
        # for us-east-1; botocore takes the region from AWS_DEFAULT_REGION instead.
        "client_kwargs": {"endpoint_url": s3_server},
    }


@pytest.fixture(scope="session")
def s3fs_factory(s3_storage_options: dict) -> Callable[..., object]:
    """``make_fs(**overrides) -> s3fs.S3FileSystem`` talking to the moto server.

    Each call returns a fresh instance (no fsspec instance cache), so a test sees
    what the server holds, not what another test's filesystem listed earlier.
    """
    s3fs = pytest.importorskip("s3fs")

    def make_fs(**overrides) -> s3fs.S3FileSystem:
        options = {**s3_storage_options, **overrides}
        return s3fs.S3FileSystem(skip_instance_cache=True, **options)

    return make_fs


_bucket_numbers = itertools.count()


@pytest.fixture
def s3_bucket(s3fs_factory) -> str:
    """A new empty bucket on the moto server; yields its name."""
    name = f"omnipq-test-{os.getpid()}-{next(_bucket_numbers)}"
    s3fs_factory().mkdir(name)
    return name
