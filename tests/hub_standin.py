"""A local stand-in for the Hugging Face Hub's upload API: a real HTTP server on 127.0.0.1 for tests.

It serves what `HfApi.create_repo` + `upload_folder` call (create repo, README metadata validation, preupload,
ndjson commit), answers every file with upload mode "regular" so contents arrive inline in the commit (no LFS/Xet
storage needed), and writes committed files under `root/<namespace>/<name>/`. Anything else gets a 404 and is
recorded in `unexpected`. It requires the bearer token it was given, binds to loopback only, and shuts itself
down after `lifetime` seconds even if a test never stops it.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import yaml

TOKEN = "hf_standin_token"
_REPO = r"(?P<repo>[\w.-]+/[\w.-]+)"
_PREUPLOAD = re.compile(rf"^/api/models/{_REPO}/preupload/(?P<rev>[^/?]+)")
_COMMIT = re.compile(rf"^/api/models/{_REPO}/commit/(?P<rev>[^/?]+)")


class HubStandIn:
    """Context manager: `with HubStandIn(tmp_path) as hub:` then point HF_ENDPOINT at `hub.endpoint`."""

    def __init__(self, root: Path, token: str = TOKEN, lifetime: float = 600.0):
        self.root = Path(root)
        self.token = token
        self.lifetime = lifetime
        self.repos: set[str] = set()
        self.commits: list[dict] = []
        self.validated_readmes: list[str] = []
        self.unexpected: list[str] = []
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), self._handler_class())
        self._server.daemon_threads = True
        self.endpoint = f"http://127.0.0.1:{self._server.server_address[1]}"

    def __enter__(self) -> HubStandIn:
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        self._timer = threading.Timer(self.lifetime, self._server.shutdown)
        self._timer.daemon = True
        self._timer.start()
        return self

    def __exit__(self, *exc) -> None:
        self._timer.cancel()
        self._server.shutdown()
        self._server.server_close()

    def files(self, repo_id: str) -> dict[str, bytes]:
        """Committed files of `repo_id`, by path in the repo."""
        folder = self.root / repo_id
        return {
            p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
        }

    # ------------------------------------------------------------------------------------------- endpoints

    def _create_repo(self, body: dict) -> tuple[int, dict]:
        repo_id = f"{body.get('organization') or 'standin-user'}/{body['name']}"
        self.repos.add(repo_id)
        return 200, {
            "url": f"{self.endpoint}/{repo_id}",
            "name": repo_id,
            "id": hashlib.sha1(repo_id.encode()).hexdigest(),
        }

    def _validate_yaml(self, body: dict) -> tuple[int, dict]:
        content = body["content"]
        self.validated_readmes.append(content)
        match = re.match(r"^---\n(.*?)\n---\n", content, re.DOTALL)
        try:
            metadata = yaml.safe_load(match.group(1)) if match else None
        except yaml.YAMLError as err:
            return 400, {"errors": [{"message": f"invalid YAML: {err}"}]}
        if not isinstance(metadata, dict):
            return 400, {"errors": [{"message": "README.md has no YAML metadata block"}]}
        return 200, {"errors": [], "warnings": []}

    def _preupload(self, repo_id: str, body: dict) -> tuple[int, dict]:
        if repo_id not in self.repos:
            return 404, {"error": f"Repository {repo_id} not found"}
        files = [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False} for f in body["files"]]
        return 200, {"files": files}

    def _commit(self, repo_id: str, raw: bytes) -> tuple[int, dict]:
        if repo_id not in self.repos:
            return 404, {"error": f"Repository {repo_id} not found"}
        lines = [json.loads(line) for line in raw.decode().splitlines() if line.strip()]
        header, operations = lines[0], lines[1:]
        written = []
        for op in operations:
            if op["key"] != "file" or op["value"].get("encoding") != "base64":
                return 400, {"error": f"the stand-in accepts inline base64 files only, got {op['key']}"}
            path = self.root / repo_id / op["value"]["path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(base64.b64decode(op["value"]["content"]))
            written.append(op["value"]["path"])
        oid = hashlib.sha1(raw).hexdigest()
        self.commits.append({"repo_id": repo_id, "summary": header["value"]["summary"], "files": written})
        return 200, {
            "commitUrl": f"{self.endpoint}/{repo_id}/commit/{oid}",
            "commitOid": oid,
            "success": True,
        }

    def _handler_class(self):
        hub = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # keep test output clean
                pass

            def _reply(self, status: int, payload: dict) -> None:
                data = json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
                raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                if self.headers.get("Authorization") != f"Bearer {hub.token}":
                    self._reply(401, {"error": "Invalid credentials in Authorization header"})
                    return
                path = self.path.split("?")[0]
                if path == "/api/repos/create":
                    self._reply(*hub._create_repo(json.loads(raw)))
                elif path == "/api/validate-yaml":
                    self._reply(*hub._validate_yaml(json.loads(raw)))
                elif m := _PREUPLOAD.match(path):
                    self._reply(*hub._preupload(m["repo"], json.loads(raw)))
                elif m := _COMMIT.match(path):
                    self._reply(*hub._commit(m["repo"], raw))
                else:
                    hub.unexpected.append(f"POST {self.path}")
                    self._reply(404, {"error": "not served by the stand-in"})

            def do_GET(self) -> None:  # noqa: N802
                hub.unexpected.append(f"GET {self.path}")
                self._reply(404, {"error": "not served by the stand-in"})

            do_HEAD = do_PUT = do_DELETE = do_GET  # noqa: N815

        return Handler
