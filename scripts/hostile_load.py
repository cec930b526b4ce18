#!/usr/bin/env python3
"""Hostile-load check of `fc4dfs serve` (docs/performance.md, "Hostile load").

Starts the given fc4dfs binary's server on loopback over a bundle and runs one scenario:

  stuck  Clients that stop reading (issue 13, fault 1): N raw TCP connections with a small
         receive buffer each POST a long ndjson request and never read. After `--wait` seconds a
         fresh 10-frame request is timed, and the worker/in-flight gauges are read.
  rss    Slow readers of whole documents (fault 2): N clients POST a long `json` request and read
         their answers at `--read-rate` bytes/s; the server's resident memory (VmRSS of its
         process) is sampled every 100 ms until every client is done or `--duration` passes.

Only the standard library is used; the figures are printed as one JSON object.
"""

import argparse
import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time


def rss_bytes(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def start_server(args):
    cmd = [
        args.binary, "serve", "--model", args.model, "--addr", f"127.0.0.1:{args.port}",
        "--workers", str(args.workers), "--request-timeout", str(args.request_timeout),
        "--max-concurrent", "64", "--queue-depth", "32",
    ] + args.serve_arg
    env = dict(os.environ, FC4DFS_LOG=os.environ.get("FC4DFS_LOG", "warn"))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            conn = http.client.HTTPConnection("127.0.0.1", args.port, timeout=2)
            conn.request("GET", "/ready")
            if conn.getresponse().status == 200:
                return proc
        except OSError:
            pass
        if proc.poll() is not None:
            sys.exit(f"the server exited with {proc.returncode}")
        time.sleep(0.2)
    proc.kill()
    sys.exit("the server never became ready")


def post_bytes(body, port):
    data = json.dumps(body).encode()
    return (
        f"POST /v1/generate HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n"
    ).encode() + data


def raw_client(port, body, rcvbuf=4096):
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    s.sendall(post_bytes(body, port))
    return s


def metric(port, name):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", "/metrics")
    text = conn.getresponse().read().decode()
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return 0.0


def fresh_request(port, label, timeout):
    t0 = time.time()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    conn.request("POST", "/v1/generate", json.dumps({"label": label, "frames": 10}),
                 {"Content-Type": "application/json"})
    response = conn.getresponse()
    response.read()
    return response.status, time.time() - t0


def stuck(args, proc):
    body = {"label": args.label, "frames": args.frames, "format": "ndjson"}
    clients = [raw_client(args.port, body) for _ in range(args.clients)]
    time.sleep(args.wait)
    busy = metric(args.port, "fc4dfs_workers_busy")
    in_flight = metric(args.port, "fc4dfs_in_flight_requests")
    status, seconds = fresh_request(args.port, args.label, args.request_timeout + 30)
    for c in clients:
        c.close()
    return {
        "scenario": "stuck", "clients": args.clients, "frames": args.frames,
        "wait_s": args.wait, "workers_busy": busy, "in_flight": in_flight,
        "fresh_status": status, "fresh_seconds": round(seconds, 2),
    }


def slow_reader(port, body, rate, done, received):
    s = raw_client(port, body)
    s.settimeout(1.0)
    total = 0
    chunk = max(1, int(rate / 10))
    while True:
        try:
            data = s.recv(chunk)
        except socket.timeout:
            continue
        except OSError:
            break
        if not data:
            break
        total += len(data)
        time.sleep(0.1)
    s.close()
    received.append(total)
    done.release()


def rss(args, proc):
    body = {"label": args.label, "frames": args.frames, "format": "json"}
    baseline = rss_bytes(proc.pid)
    done = threading.Semaphore(0)
    received = []
    threads = [
        threading.Thread(target=slow_reader, args=(args.port, body, args.read_rate, done, received),
                         daemon=True)
        for _ in range(args.clients)
    ]
    for t in threads:
        t.start()
    peak = baseline
    t0 = time.time()
    while time.time() - t0 < args.duration and len(received) < args.clients:
        peak = max(peak, rss_bytes(proc.pid))
        time.sleep(0.1)
    return {
        "scenario": "rss", "clients": args.clients, "frames": args.frames,
        "read_rate_bytes_per_s": args.read_rate, "duration_s": round(time.time() - t0, 1),
        "clients_finished": len(received), "baseline_rss_mb": round(baseline / 2**20, 1),
        "peak_rss_mb": round(peak / 2**20, 1),
        "peak_over_baseline_mb": round((peak - baseline) / 2**20, 1),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("scenario", choices=["stuck", "rss"])
    p.add_argument("--binary", default="target/release/fc4dfs")
    p.add_argument("--model", default="models/default")
    p.add_argument("--port", type=int, default=18080)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--request-timeout", type=int, default=10)
    p.add_argument("--clients", type=int, default=6)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--label", default="high_smile")
    p.add_argument("--wait", type=float, default=18.0, help="stuck: seconds before the fresh request")
    p.add_argument("--read-rate", type=int, default=64 * 1024, help="rss: bytes/s per reader")
    p.add_argument("--duration", type=float, default=60.0, help="rss: most seconds to sample")
    p.add_argument("--serve-arg", action="append", default=[], help="extra `serve` argument")
    args = p.parse_args()
    proc = start_server(args)
    try:
        result = stuck(args, proc) if args.scenario == "stuck" else rss(args, proc)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
