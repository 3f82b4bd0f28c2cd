"""The resumable downloader against a local HTTP server (127.0.0.1, ephemeral port)."""

import hashlib
import importlib.util
import io
import socket
import tarfile
import threading
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from smdnets.data.download import download, extract, fetch

ROOT = Path(__file__).resolve().parents[1]


class _Handler(BaseHTTPRequestHandler):
    """Serves ``server.files[path]``; supports ``Range: bytes=N-``.

    ``server.cut_after``: if set, the next response announces the full length but the
    connection is closed after that many body bytes (then the setting is cleared).
    ``server.ignore_range``: answer 200 with the whole file even when a Range is asked.
    """

    def do_GET(self):  # noqa: N802 (http.server API)
        srv = self.server
        srv.log.append((self.path, self.headers.get("Range")))
        data = srv.files.get(self.path)
        if data is None:
            self.send_error(404)
            return
        start = 0
        rng = self.headers.get("Range")
        if rng and not srv.ignore_range:
            start = int(rng.removeprefix("bytes=").split("-")[0])
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if srv.cut_after is not None:
            body, srv.cut_after = body[: srv.cut_after], None
            self.wfile.write(body)
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def _zip_bytes(n_files=3, size=50_000) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for i in range(n_files):
            zf.writestr(f"scene/Image0/{i:05d}.bin", bytes([i]) * size)
    return buf.getvalue()


@pytest.fixture()
def server():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.files, srv.log, srv.cut_after, srv.ignore_range = {}, [], None, False
    srv.payload = _zip_bytes()
    srv.files["/data.zip"] = srv.payload
    srv.url = f"http://127.0.0.1:{srv.server_address[1]}"
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def test_full_download_with_checksum(server, tmp_path):
    sha = hashlib.sha256(server.payload).hexdigest()
    out = download(
        f"{server.url}/data.zip", tmp_path / "d" / "data.zip", sha256=sha, progress=False
    )
    assert out.read_bytes() == server.payload
    assert sorted(p.name for p in out.parent.iterdir()) == ["data.zip"]  # no .part left
    # An existing verified file is not downloaded again.
    download(f"{server.url}/data.zip", out, sha256=sha, progress=False)
    assert len(server.log) == 1


def test_interrupted_download_resumes(server, tmp_path):
    url, dest = f"{server.url}/data.zip", tmp_path / "data.zip"
    k = 12_345
    server.cut_after = k
    with pytest.raises(RuntimeError, match=r"partial file .*data\.zip\.part is kept"):
        download(url, dest, retries=0, progress=False)
    part = tmp_path / "data.zip.part"
    assert part.stat().st_size == k and not dest.exists()
    sha = hashlib.sha256(server.payload).hexdigest()
    download(url, dest, sha256=sha, progress=False)
    assert dest.read_bytes() == server.payload and not part.exists()
    assert server.log[-1] == ("/data.zip", f"bytes={k}-")  # only the rest was requested


def test_dropped_connection_is_retried_within_one_call(server, tmp_path):
    server.cut_after = 1000
    dest = download(f"{server.url}/data.zip", tmp_path / "x.zip", retries=2, progress=False)
    assert dest.read_bytes() == server.payload
    assert [r for _, r in server.log] == [None, "bytes=1000-"]


def test_server_ignoring_range_restarts(server, tmp_path):
    (tmp_path / "data.zip.part").write_bytes(b"garbage-prefix")
    server.ignore_range = True
    dest = download(f"{server.url}/data.zip", tmp_path / "data.zip", progress=False)
    assert dest.read_bytes() == server.payload


def test_complete_part_file_is_finalised(server, tmp_path):
    (tmp_path / "data.zip.part").write_bytes(server.payload)
    dest = download(f"{server.url}/data.zip", tmp_path / "data.zip", progress=False)
    assert dest.read_bytes() == server.payload  # the server answered 416 (nothing left)


def test_wrong_checksum_leaves_no_file(server, tmp_path):
    dest = tmp_path / "data.zip"
    with pytest.raises(ValueError, match="checksum mismatch"):
        download(f"{server.url}/data.zip", dest, sha256="0" * 64, progress=False)
    assert not dest.exists() and not (tmp_path / "data.zip.part").exists()


def test_http_error_and_unreachable_host(server, tmp_path):
    with pytest.raises(RuntimeError, match="HTTP 404.*download manually"):
        download(f"{server.url}/missing.zip", tmp_path / "m.zip", progress=False)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens on this port any more
    dest = tmp_path / "u.zip"
    with pytest.raises(RuntimeError, match=rf"cannot reach 127\.0\.0\.1:{port}.*download manually"):
        download(f"http://127.0.0.1:{port}/u.zip", dest, progress=False, timeout=5)
    assert not dest.exists()


def test_extract_zip_tar_and_unsafe_members(tmp_path):
    (tmp_path / "a.zip").write_bytes(_zip_bytes(2, 10))
    files = extract(tmp_path / "a.zip", tmp_path / "out")
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in files) == [
        "scene/Image0/00000.bin",
        "scene/Image0/00001.bin",
    ]
    with zipfile.ZipFile(tmp_path / "evil.zip", "w") as zf:
        zf.writestr("ok.txt", "fine")
        zf.writestr("../evil.txt", "bad")
    with pytest.raises(ValueError, match="unsafe"):
        extract(tmp_path / "evil.zip", tmp_path / "out2")
    assert not (tmp_path / "evil.txt").exists() and not (tmp_path / "out2" / "ok.txt").exists()
    with tarfile.open(tmp_path / "a.tar.gz", "w:gz") as tf:
        for name, data in (("training/instance/000000_10.png", b"x"), ("training/image_2/a", b"y")):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
        link = tarfile.TarInfo("link")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tf.addfile(link)
    sel = extract(
        tmp_path / "a.tar.gz", tmp_path / "t", members=lambda n: n.startswith("training/instance/")
    )
    assert [p.name for p in sel] == ["000000_10.png"]
    with pytest.raises(ValueError, match="not a regular file"):
        extract(tmp_path / "a.tar.gz", tmp_path / "t2")


def test_fetch_extracts_once(server, tmp_path):
    dest = fetch(f"{server.url}/data.zip", tmp_path / "arch", tmp_path / "root", progress=False)
    assert (dest / "scene" / "Image0" / "00002.bin").is_file()
    fetch(f"{server.url}/data.zip", tmp_path / "arch", tmp_path / "root", progress=False)
    assert len(server.log) == 1  # the marker made the second call a no-op


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "data_scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_data_scripts_official_urls(capsys):
    _script("download_unrealstereo4k").main(["--dry-run", "--scenes", "0", "8"])
    _script("download_kitti").main(["--dry-run", "--instance"])
    _script("download_middlebury").main(["--dry-run", "--res", "Q", "F", "--right-gt"])
    urls = capsys.readouterr().out.split()
    assert urls == [
        "https://s3.eu-central-1.amazonaws.com/avg-projects/smd_nets/UnrealStereo4K_00000.zip",
        "https://s3.eu-central-1.amazonaws.com/avg-projects/smd_nets/UnrealStereo4K_00008.zip",
        "https://s3.eu-central-1.amazonaws.com/avg-kitti/data_scene_flow.zip",
        "https://s3.eu-central-1.amazonaws.com/avg-kitti/data_semantics.zip",
        *(
            f"https://vision.middlebury.edu/stereo/submit3/zip/MiddEval3-{n}-{r}.zip"
            for r in "QF"
            for n in ("data", "GT0", "GT1")
        ),
    ]
