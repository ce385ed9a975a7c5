"""A small client for the gonio HTTP API, for lab scripts (Python 3.9+, standard library only).

    from gonio_client import Gonio
    g = Gonio("http://127.0.0.1:8620", key="...")
    sample = g.create_sample("Al 10um", "Al")
    g.upload_afm(sample["id"], ["scan.gsf"], azimuth_deg=0, batch="b1")
    sweep = g.create_sweep(sample["id"], plan={"theta_l_deg": [-30, -25, -20]})
    g.wait_sweep(sweep["sweep"]["id"])

Every call raises `GonioError` (with the status and the server's error code and message) when
the server answers an error. Lists return the whole list (`iterate` follows `next_before`).
"""

import json
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid


class GonioError(Exception):
    def __init__(self, status, code, message, details=None):
        super().__init__(f"HTTP {status} {code}: {message}")
        self.status, self.code, self.message, self.details = status, code, message, details


class Gonio:
    def __init__(self, base_url, key=None, timeout_s=60.0):
        self.base = base_url.rstrip("/")
        self.key = key
        self.timeout_s = timeout_s

    # -- transport ------------------------------------------------------------------------

    def _request(self, method, path, body=None, content_type=None, query=None, raw=False):
        url = self.base + path
        if query:
            url += "?" + urllib.parse.urlencode(
                {k: (str(v).lower() if isinstance(v, bool) else v) for k, v in query.items() if v is not None}
            )
        headers = {}
        if self.key:
            headers["Authorization"] = f"Bearer {self.key}"
        data = None
        if body is not None and content_type is None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        elif body is not None:
            data = body
            headers["Content-Type"] = content_type
        req = urllib.request.Request(url, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
                payload = r.read()
                if raw:
                    return r.headers.get("Content-Type", ""), payload
                return json.loads(payload) if payload else None
        except urllib.error.HTTPError as e:
            text = e.read()
            try:
                err = json.loads(text)["error"]
            except (ValueError, KeyError, TypeError):
                raise GonioError(e.code, "unreadable", text[:200].decode(errors="replace")) from None
            raise GonioError(e.code, err.get("code"), err.get("message"), err.get("details")) from None

    def get(self, path, **query):
        return self._request("GET", path, query=query)

    def post(self, path, body=None, **query):
        return self._request("POST", path, body if body is not None else {}, query=query)

    def iterate(self, path, **query):
        """Every item of a paginated list, newest first."""
        before = None
        while True:
            page = self.get(path, before=before, **query)
            yield from page["items"]
            before = page.get("next_before")
            if before is None:
                return

    # -- samples and AFM ------------------------------------------------------------------

    def create_sample(self, name, material, notes=""):
        return self.post("/api/v1/samples", {"name": name, "material": material, "notes": notes})

    def upload_afm(self, sample_id, files, azimuth_deg=0.0, batch=None, channel=None):
        """Uploads one tilt batch; `files` are paths or (name, bytes) pairs."""
        boundary = uuid.uuid4().hex
        parts = []

        def text_part(name, value):
            parts.append(
                f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
            )

        text_part("azimuth_deg", azimuth_deg)
        if batch is not None:
            text_part("batch", batch)
        if channel is not None:
            text_part("channel", channel)
        for f in files:
            if isinstance(f, tuple):
                name, data = f
            else:
                name = str(f).replace("\\", "/").rsplit("/", 1)[-1]
                with open(f, "rb") as fh:
                    data = fh.read()
            parts.append(
                (
                    f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n'
                    "Content-Type: application/octet-stream\r\n\r\n"
                ).encode()
                + data
                + b"\r\n"
            )
        body = b"".join(parts) + f"--{boundary}--\r\n".encode()
        return self._request(
            "POST",
            f"/api/v1/samples/{sample_id}/afm",
            body,
            content_type=f"multipart/form-data; boundary={boundary}",
        )

    # -- sweeps ---------------------------------------------------------------------------

    def dry_run(self, sample_id, plan=None):
        return self.post("/api/v1/sweeps", {"sample_id": sample_id, "plan": plan or {}}, dry_run=True)

    def create_sweep(self, sample_id, plan=None, priority=0):
        return self.post("/api/v1/sweeps", {"sample_id": sample_id, "plan": plan or {}, "priority": priority})

    def sweep(self, sweep_id):
        return self.get(f"/api/v1/sweeps/{sweep_id}")

    def points(self, sweep_id):
        out, after = [], None
        while True:
            page = self.get(f"/api/v1/sweeps/{sweep_id}/points", after=after)
            out += page["items"]
            after = page.get("next_after")
            if after is None:
                return out

    def cancel_sweep(self, sweep_id):
        return self.post(f"/api/v1/sweeps/{sweep_id}/cancel")

    def wait_sweep(self, sweep_id, timeout_s=600.0, poll_s=0.5):
        """Waits until the sweep is completed, aborted, failed or interrupted; returns it."""
        return self._wait(lambda: self.sweep(sweep_id), lambda s: s["state"] not in ("queued", "running", "paused"), timeout_s, poll_s)

    # -- predictions and calibrations -----------------------------------------------------

    def create_prediction(self, sample_id, **params):
        return self.post("/api/v1/predictions", {"sample_id": sample_id, **params})

    def prediction(self, prediction_id):
        return self.get(f"/api/v1/predictions/{prediction_id}")

    def prediction_csv(self, prediction_id, components=False):
        _, body = self._request(
            "GET", f"/api/v1/predictions/{prediction_id}", query={"format": "csv", "components": components}, raw=True
        )
        return body.decode()

    def plot(self, prediction_id, fmt="svg"):
        return self._request("GET", f"/api/v1/predictions/{prediction_id}/plot", query={"format": fmt}, raw=True)

    def wait_prediction(self, prediction_id, timeout_s=600.0, poll_s=0.5):
        return self._wait(lambda: self.prediction(prediction_id), lambda p: p["state"] != "pending", timeout_s, poll_s)

    def calibrate(self, sweep_id, prediction_id, setup=None):
        body = {"sweep_id": sweep_id, "prediction_id": prediction_id}
        if setup is not None:
            body["setup"] = setup
        return self.post("/api/v1/calibrations", body)

    def compare(self, prediction_id, sweep_id=None, calibration_id=None):
        return self.get(f"/api/v1/predictions/{prediction_id}/compare", sweep_id=sweep_id, calibration_id=calibration_id)

    # -- jobs and instrument --------------------------------------------------------------

    def job(self, job_id):
        return self.get(f"/api/v1/jobs/{job_id}")

    def instrument(self):
        return self.get("/api/v1/instrument")

    def move(self, position_deg):
        return self.post("/api/v1/instrument/move", {"position_deg": position_deg})

    def stop(self):
        return self.post("/api/v1/instrument/stop")

    @staticmethod
    def _wait(fetch, done, timeout_s, poll_s):
        deadline = time.monotonic() + timeout_s
        while True:
            v = fetch()
            if done(v):
                return v
            if time.monotonic() > deadline:
                raise TimeoutError(f"still {v.get('state')} after {timeout_s} s")
            time.sleep(poll_s)
