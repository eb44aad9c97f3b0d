"""A real S3-protocol server for the tests: moto's ``ThreadedMotoServer`` on a free 127.0.0.1 port (HTTP), with test
credentials in the environment and one empty bucket; stopped afterwards. Tests skip with the reason when moto
(``pip install 'moto[server]'``, the dev extra) is missing."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from tests.orchestrate.servers import LOOPBACK, free_port

#: Test credentials (moto accepts any): what the sweep and its Ray workers read from the environment.
S3_TEST_ENV = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


@dataclass(frozen=True)
class S3Server:
    """A running S3 server: its ``endpoint`` (``127.0.0.1:PORT``) and a bucket created in it."""

    endpoint: str
    bucket: str

    def uri(self, prefix: str) -> str:
        """``s3://<bucket>/<prefix>`` with the query parameters that point pyarrow at this server."""
        return f"s3://{self.bucket}/{prefix}?endpoint_override={self.endpoint}&scheme=http"

    def client(self) -> Any:
        """A boto3 S3 client of this server."""
        import boto3

        return boto3.client("s3", endpoint_url=f"http://{self.endpoint}", region_name=S3_TEST_ENV["AWS_DEFAULT_REGION"],
                            aws_access_key_id=S3_TEST_ENV["AWS_ACCESS_KEY_ID"],
                            aws_secret_access_key=S3_TEST_ENV["AWS_SECRET_ACCESS_KEY"])

    def keys(self, prefix: str) -> list[str]:
        """Every object key under ``prefix`` in the bucket."""
        keys: list[str] = []
        for page in self.client().get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix):
            keys += [item["Key"] for item in page.get("Contents", [])]
        return keys


@contextlib.contextmanager
def s3_server(bucket: str = "acfnet-test") -> Iterator[S3Server]:
    """Start moto's S3 server on 127.0.0.1 with :data:`S3_TEST_ENV` set in ``os.environ`` (so that Ray processes
    started in the block inherit it), create ``bucket``, yield; then stop the server and restore the environment."""
    server_module = pytest.importorskip("moto.server", reason="moto[server] is not installed (dev extra)")
    port = free_port()
    server = server_module.ThreadedMotoServer(ip_address=LOOPBACK, port=port, verbose=False)
    saved = {key: os.environ.get(key) for key in S3_TEST_ENV}
    os.environ.update(S3_TEST_ENV)
    server.start()
    try:
        s3 = S3Server(endpoint=f"{LOOPBACK}:{port}", bucket=bucket)
        s3.client().create_bucket(Bucket=bucket)
        yield s3
    finally:
        server.stop()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
