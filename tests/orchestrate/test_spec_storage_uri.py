"""Issue #13: a sweep's ``storage`` may be a URI pyarrow opens (``s3://…?endpoint_override=…``, ``gs://``,
``file:///``), checked when the file is read; the node-local things go to ``workdir`` (default ``runs/<name>``
beside the file for a URI, the storage folder itself for a path, so that a path storage's layout is unchanged).
Also: ``--fresh``'s deletion of the experiment in a real S3 server (moto on 127.0.0.1), no Ray."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import parse_qsl, urlsplit

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from orchestrate.spec import SweepError, expand_trials, load_sweep
from orchestrate.storage import child, suffixed, uri_problem
from tests.orchestrate.conftest import write_tiny_sweep
from tests.orchestrate.s3_server import s3_server

S3 = "s3://acfnet-test/sweeps/tiny?endpoint_override=127.0.0.1:9&scheme=http"


def test_a_path_storage_keeps_its_layout(tmp_path):
    spec = load_sweep(write_tiny_sweep(tmp_path, storage="out/tiny"))
    assert spec.storage == tmp_path / "out" / "tiny" and not spec.storage_is_uri
    assert spec.workdir == spec.storage
    assert spec.trials_dir == spec.storage / "trials" and spec.report_dir == spec.storage / "report"
    assert spec.mlflow.tracking_uri == f"sqlite:///{spec.storage / 'mlflow.db'}"
    smoke = load_sweep(write_tiny_sweep(tmp_path, storage="out/tiny"), smoke=True)
    assert smoke.storage == smoke.workdir == tmp_path / "out" / "tiny-smoke"


def test_a_uri_storage_puts_the_local_things_in_the_workdir(tmp_path):
    spec = load_sweep(write_tiny_sweep(tmp_path, storage=S3))
    assert spec.storage == S3 and spec.storage_is_uri
    assert spec.workdir == tmp_path / "runs" / "tiny"
    assert expand_trials(spec)[0].out_dir.parent == tmp_path / "runs" / "tiny" / "trials"
    assert spec.report_dir == tmp_path / "runs" / "tiny" / "report"
    assert spec.mlflow.tracking_uri == f"sqlite:///{tmp_path / 'runs' / 'tiny' / 'mlflow.db'}"
    assert spec.mlflow.artifact_location == (tmp_path / "runs" / "tiny" / "mlartifacts").as_uri()

    smoke = load_sweep(write_tiny_sweep(tmp_path, storage=S3), smoke=True)
    assert smoke.storage == "s3://acfnet-test/sweeps/tiny-smoke?endpoint_override=127.0.0.1:9&scheme=http"
    assert smoke.workdir == tmp_path / "runs" / "tiny-smoke"


def test_an_explicit_workdir_is_resolved_against_the_sweep_file_and_suffixed_for_smoke(tmp_path):
    for storage in (S3, "shared/tiny"):
        path = write_tiny_sweep(tmp_path, storage=storage, workdir="local/tiny")
        spec = load_sweep(path)
        assert spec.workdir == tmp_path / "local" / "tiny" and spec.trials_dir == spec.workdir / "trials"
        assert load_sweep(path, smoke=True).workdir == tmp_path / "local" / "tiny-smoke"
    spec = load_sweep(write_tiny_sweep(tmp_path, storage=S3, smoke={"workdir": "/tmp/elsewhere"}), smoke=True)
    assert spec.workdir == Path("/tmp/elsewhere")


def test_file_uris_are_accepted(tmp_path):
    spec = load_sweep(write_tiny_sweep(tmp_path, storage=(tmp_path / "store").as_uri()))
    assert spec.storage == (tmp_path / "store").as_uri() and spec.workdir == tmp_path / "runs" / "tiny"


@pytest.mark.parametrize(("storage", "where", "expected"), [
    ("foo://bucket/x", "storage", r"pyarrow cannot open 'foo://bucket/x'.*Unrecognized filesystem.*s3://bucket/prefix"),
    ("s3://acfnet-test/x?bogus=1", "storage", r"Unexpected query parameter"),
    ("s3:///x", "storage", r"Missing bucket name"),
    ("s3://?endpoint_override=127.0.0.1:9", "storage", r"names no bucket or folder"),
    ("s3://key:secret@bucket/x", "storage", r"carries credentials.*AWS_ACCESS_KEY_ID"),
    ("s3://bucket/x?endpoint_override=127.0.0.1:9&secret_key=s", "storage", r"carries credentials"),
    ("", "storage", r"expected a folder path or a URI such as s3://bucket/prefix, got ''"),
    ("s3://bucket/x\x00y", "storage", r"expected a folder path or a URI such as s3://bucket/prefix"),
])
def test_a_bad_uri_is_refused_naming_the_key_the_file_and_the_fix(tmp_path, storage, where, expected):
    path = write_tiny_sweep(tmp_path, storage=storage)
    with pytest.raises(SweepError, match=expected) as info:
        load_sweep(path)
    assert info.value.key == where and str(path) in str(info.value)


def test_bad_smoke_storage_and_uri_workdir_are_refused(tmp_path):
    path = write_tiny_sweep(tmp_path, storage=S3, smoke={"storage": "nope://x/y"})
    with pytest.raises(SweepError, match="pyarrow cannot open") as info:
        load_sweep(path)
    assert info.value.key == "smoke.storage"
    path = write_tiny_sweep(tmp_path, storage=S3, workdir="s3://acfnet-test/local")
    with pytest.raises(SweepError, match="expected a local folder path") as info:
        load_sweep(path)
    assert info.value.key == "workdir"


_SEGMENT = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1, max_size=12)


@settings(deadline=None, max_examples=60)  # pyarrow's first import and a busy machine: no per-example deadline
@given(bucket=_SEGMENT, parts=st.lists(_SEGMENT, max_size=3), endpoint=st.integers(1, 65535),
       suffix=st.sampled_from(["-smoke", "-x"]))
def test_suffix_and_child_keep_the_scheme_bucket_and_query(bucket, parts, endpoint, suffix):
    query = f"endpoint_override=127.0.0.1:{endpoint}&scheme=http"
    uri = f"s3://{bucket}/{'/'.join(parts)}?{query}"
    for derived, last in ((suffixed(uri, suffix), None), (child(uri, "tune"), "tune")):
        split = urlsplit(derived)
        assert (split.scheme, split.netloc, split.query) == ("s3", bucket, query)
        segments = [s for s in split.path.split("/") if s]
        if last is not None:
            assert segments == [*parts, "tune"]
        elif parts:
            assert segments == [*parts[:-1], parts[-1] + suffix]
        else:
            assert segments == [suffix.lstrip("-")]  # a bare bucket gets a folder, not another bucket
        assert dict(parse_qsl(split.query)) == {"endpoint_override": f"127.0.0.1:{endpoint}", "scheme": "http"}
        assert uri_problem(derived) is None


def test_fresh_deletes_the_experiment_in_the_bucket_and_the_workdir_only(tmp_path):
    """``--fresh`` (orchestrate.sweep._fresh_start) on a real S3 server: the sweep's ``tune/`` under the URI goes,
    another object under the same bucket stays, and so does nothing local but the workdir."""
    from orchestrate.sweep import _fresh_start

    with s3_server() as s3:
        client = s3.client()
        for key in ("sweeps/tiny/tune/experiment_state.json", "sweeps/tiny/tune/t/checkpoint_000000/step.pt",
                    "sweeps/other/keep.txt"):
            client.put_object(Bucket=s3.bucket, Key=key, Body=b"x")
        spec = load_sweep(write_tiny_sweep(tmp_path, storage=s3.uri("sweeps/tiny")))
        (spec.trials_dir / "t").mkdir(parents=True)
        _fresh_start(spec)
        keys = s3.keys("sweeps/")
        assert not [k for k in keys if k.startswith("sweeps/tiny/tune")], keys
        assert "sweeps/other/keep.txt" in keys  # (pyarrow leaves an empty 'sweeps/tiny/' marker: the parent)
        assert not spec.workdir.exists() and (tmp_path / "base.yaml").is_file()

        (spec.workdir / "notes").mkdir(parents=True)  # a folder that is not a sweep's: refused, kept
        with pytest.raises(Exception, match=r"workdir.*not a sweep workdir folder"):
            _fresh_start(spec)
        assert (spec.workdir / "notes").is_dir()


def test_only_the_object_store_credential_variables_that_are_set_travel_to_cluster_trials():
    from orchestrate.cluster import variables_set
    from orchestrate.storage import STORAGE_CREDENTIAL_VARS

    environ = {"AWS_ACCESS_KEY_ID": "id", "AWS_SECRET_ACCESS_KEY": "secret", "AWS_SESSION_TOKEN": "", "HOME": "/root",
               "GOOGLE_APPLICATION_CREDENTIALS": "/etc/gcs.json"}
    assert variables_set(STORAGE_CREDENTIAL_VARS, environ) == {
        "AWS_ACCESS_KEY_ID": "id", "AWS_SECRET_ACCESS_KEY": "secret", "GOOGLE_APPLICATION_CREDENTIALS": "/etc/gcs.json"}
