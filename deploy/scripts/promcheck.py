#!/usr/bin/env python3
"""Helpers for prometheus-roundtrip.sh (standard library only).

  promcheck.py free-port
  promcheck.py dashboard DASHBOARD.json                  parse, print its queries' metric names
  promcheck.py exported METRICS_URL DASHBOARD.json RULES.yml
        every worldfly_* name in the dashboard's queries and the alert rules is
        a series the live server exports (histogram: NAME_bucket/_sum/_count)
  promcheck.py declared METRICS_RS DASHBOARD.json RULES.yml
        every worldfly_* base name used is a constant in server/src/metrics.rs
  promcheck.py server-count METRICS_URL NAME             a counter/_count value from /metrics
  promcheck.py wait-value PROM_URL QUERY MIN TIMEOUT_S   poll /api/v1/query until sum(value) >= MIN
  promcheck.py wait-ready PROM_URL TIMEOUT_S
  promcheck.py rules PROM_URL RULE_COUNT                 rules loaded and healthy
  promcheck.py dashboard-queries PROM_URL DASHBOARD.json evaluate every panel query
"""
import json
import re
import socket
import sys
import time
import urllib.parse
import urllib.request

NAME = re.compile(r"\b(worldfly_[a-zA-Z0-9_]+)\b")


def fail(msg):
    print(f"promcheck: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def get(url, timeout=5):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode()


def dashboard_exprs(path):
    with open(path) as f:
        dash = json.load(f)
    out = []

    def walk(panels):
        for p in panels:
            for t in p.get("targets", []):
                if t.get("expr"):
                    out.append((p.get("title", "?"), t["expr"]))
            walk(p.get("panels", []))

    walk(dash.get("panels", []))
    for v in dash.get("templating", {}).get("list", []):
        q = v.get("query")
        if isinstance(q, dict):
            q = q.get("query")
        if v.get("type") == "query" and q:
            out.append((f"variable {v.get('name')}", q))
    if not out:
        fail(f"{path}: no queries found")
    return dash, out


def rule_exprs(path):
    # alerts.yml without a YAML parser: `expr:` is either inline or a `|` block.
    exprs, lines = [], open(path).read().splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)expr:\s*(.*)$", lines[i])
        if m:
            indent, rest = len(m.group(1)), m.group(2).strip()
            if rest in ("|", ">", "|-", ">-"):
                block = []
                i += 1
                while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > indent):
                    block.append(lines[i].strip())
                    i += 1
                exprs.append(" ".join(block))
                continue
            exprs.append(rest)
        i += 1
    if not exprs:
        fail(f"{path}: no expr found")
    return exprs


def exported_series(metrics_text):
    names, types = set(), {}
    for line in metrics_text.splitlines():
        if line.startswith("# TYPE "):
            parts = line.split()
            if len(parts) >= 4:
                types[parts[2]] = parts[3]
        elif line and not line.startswith("#"):
            names.add(re.split(r"[{\s]", line, 1)[0])
    return names, types


def substitute(expr):
    return (expr.replace("$__rate_interval", "1m").replace("$__interval", "15s")
            .replace("$job", "worldfly-server").replace("$instance", ".*"))


def main():
    cmd, args = sys.argv[1], sys.argv[2:]
    if cmd == "free-port":
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        print(s.getsockname()[1])
        s.close()
    elif cmd == "dashboard":
        dash, exprs = dashboard_exprs(args[0])
        names = sorted({n for _, e in exprs for n in NAME.findall(e)})
        print(f"dashboard '{dash.get('title')}': {len(dash.get('panels', []))} panels, {len(exprs)} queries, metrics: {' '.join(names)}")
    elif cmd == "exported":
        url, dash_path, rules_path = args
        names, types = exported_series(get(url))
        _, exprs = dashboard_exprs(dash_path)
        used = {}
        for where, e in exprs:
            for n in NAME.findall(e):
                used.setdefault(n, set()).add(f"dashboard: {where}")
        for e in rule_exprs(rules_path):
            for n in NAME.findall(e):
                used.setdefault(n, set()).add("alerts.yml")
        missing = []
        for n in sorted(used):
            base = re.sub(r"_(bucket|sum|count)$", "", n)
            ok = n in names or (n == base and types.get(n) == "histogram" and f"{n}_count" in names)
            if n != base and types.get(base) not in (None, "histogram", "summary"):
                ok = False  # e.g. a counter queried as if it were a histogram
            print(f"  {'ok     ' if ok else 'MISSING'} {n}  ({types.get(base, types.get(n, '?'))}; {', '.join(sorted(used[n]))})")
            if not ok:
                missing.append(n)
        if missing:
            fail(f"queried but not exported by the live server ({url}): {' '.join(missing)}")
        print(f"promcheck: all {len(used)} worldfly_* metric names in the dashboard and alert rules are exported by the live server")
    elif cmd == "declared":
        rs_path, dash_path, rules_path = args
        declared = set(re.findall(r'"(worldfly_[a-z0-9_]+)"', open(rs_path).read()))
        _, exprs = dashboard_exprs(dash_path)
        used = {n for _, e in exprs for n in NAME.findall(e)} | {n for e in rule_exprs(rules_path) for n in NAME.findall(e)}
        missing = sorted(n for n in used if n not in declared and re.sub(r"_(bucket|sum|count)$", "", n) not in declared)
        if missing:
            fail(f"used in the dashboard/alerts but not declared in {rs_path}: {' '.join(missing)}")
        print(f"promcheck: all {len(used)} metric names used are declared in {rs_path} ({len(declared)} declared)")
    elif cmd == "server-count":
        url, name = args
        total, seen = 0.0, False
        for line in get(url).splitlines():
            if line.startswith(name + " ") or line.startswith(name + "{"):
                total += float(line.rsplit(" ", 1)[1])
                seen = True
        if not seen:
            fail(f"{name} not in {url}")
        print(int(total) if total.is_integer() else total)
    elif cmd == "wait-ready":
        url, timeout = args[0], float(args[1])
        end = time.time() + timeout
        while time.time() < end:
            try:
                get(url + "/-/ready", timeout=2)
                return
            except Exception:
                time.sleep(0.3)
        fail(f"Prometheus at {url} not ready after {timeout} s")
    elif cmd == "wait-value":
        url, query, minimum, timeout = args[0], args[1], float(args[2]), float(args[3])
        end, last = time.time() + timeout, None
        while time.time() < end:
            try:
                body = json.loads(get(f"{url}/api/v1/query?" + urllib.parse.urlencode({"query": query})))
                if body.get("status") == "success":
                    result = body["data"]["result"]
                    if result:
                        last = sum(float(r["value"][1]) for r in result)
                        if last >= minimum:
                            labels = [r["metric"] for r in result]
                            print(f"{last:g}")
                            print(f"promcheck: {query} = {last:g} (>= {minimum:g}) via {url}/api/v1/query; series {labels}", file=sys.stderr)
                            return
            except Exception as e:  # not up yet, keep polling
                last = f"error: {e}"
            time.sleep(0.5)
        fail(f"{query} never reached {minimum:g} within {timeout} s (last: {last})")
    elif cmd == "rules":
        url, expected = args[0], int(args[1])
        body = json.loads(get(f"{url}/api/v1/rules"))
        rules = [r for g in body["data"]["groups"] for r in g["rules"]]
        bad = [r["name"] for r in rules if r.get("health") not in ("ok", "unknown")]
        if len(rules) != expected or bad:
            fail(f"expected {expected} healthy rules, got {len(rules)} ({bad} unhealthy)")
        print(f"promcheck: {len(rules)} alert rules loaded: " + ", ".join(f"{r['name']}={r.get('state')}" for r in rules))
    elif cmd == "dashboard-queries":
        url, path = args
        _, exprs = dashboard_exprs(path)
        empty = []
        for where, e in exprs:
            if where.startswith("variable"):
                continue
            body = json.loads(get(f"{url}/api/v1/query?" + urllib.parse.urlencode({"query": substitute(e)})))
            if body.get("status") != "success":
                fail(f"panel '{where}': query rejected by Prometheus: {body.get('error')}: {e}")
            if not body["data"]["result"]:
                empty.append(where)
        print(f"promcheck: all {len(exprs) - sum(w.startswith('variable') for w, _ in exprs)} panel queries accepted by Prometheus"
              + (f"; empty so far: {sorted(set(empty))}" if empty else "; every one returned data"))
        if empty and "--require-data" in sys.argv:
            fail(f"panels without data: {sorted(set(empty))}")
    else:
        fail(f"unknown command {cmd}")


if __name__ == "__main__":
    main()
