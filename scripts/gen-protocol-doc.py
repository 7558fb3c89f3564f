#!/usr/bin/env python3
"""Writes docs/protocol.md from proto/schema/methods.json (the schema the daemon validates against).

Run after changing the schema:  python3 scripts/gen-protocol-doc.py
tests/system/test_protocol_doc.py fails when the document and the schema disagree.
"""
import json
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def typ(p):
    t = p.get("type", "any")
    return " or ".join(t) if isinstance(t, list) else t


def constraints(p):
    out = []
    for k, label in (("minimum", ">="), ("maximum", "<="), ("exclusiveMinimum", ">"), ("exclusiveMaximum", "<"),
                     ("minLength", "min length"), ("maxLength", "max length"), ("minItems", "min items"),
                     ("maxItems", "max items")):
        if k in p:
            out.append(f"{label} {p[k]}")
    if "enum" in p:
        out.append("one of " + ", ".join(f"`{json.dumps(e)}`" for e in p["enum"]))
    if "items" in p and "enum" in p["items"]:
        out.append("items: " + ", ".join(f"`{e}`" for e in p["items"]["enum"]))
    if "default" in p:
        out.append(f"default `{json.dumps(p['default'])}`")
    return "; ".join(out)


def params_table(schema, lines, prefix=""):
    props = schema.get("properties", {})
    if not props:
        lines.append("No parameters.\n")
        return
    req = set(schema.get("required", []))
    lines.append("| parameter | type | required | constraints | description |")
    lines.append("|---|---|---|---|---|")
    for name, p in props.items():
        lines.append(f"| `{prefix}{name}` | {typ(p)} | {'yes' if name in req else 'no'} | {constraints(p)} | "
                     f"{p.get('description', '')} |")
    lines.append("")


def main():
    schema = json.load(open(os.path.join(ROOT, "proto", "schema", "methods.json")))
    L = []
    L.append("# psfcamd protocol reference\n")
    L.append("Generated from `proto/schema/methods.json` by `scripts/gen-protocol-doc.py`; the daemon validates "
             "every request against that same file.\n")
    L.append(f"Protocol version **{schema['protocol']}**. {schema['transport']}\n")
    L.append("""## Framing and conventions

- One JSON-RPC 2.0 request object per line; replies come back on the same connection in order,
  interleaved with notifications (no `id`) for subscribed events.
- Parameters are named (`params` is an object). Unknown parameters are an error.
- A line longer than `max_message_bytes` (1 MiB by default) is discarded and answered with
  `invalid_request` (`data.limit = "max_message_bytes"`); the connection stays usable.
- Every error carries `data.name` (the code's name) and, where one parameter is at fault,
  `data.field` with its path (`params.params.frame_rate_hz`).
- A request is parsed under limits checked while it is read: nesting depth (64), object members
  (10000), array length (100000), string length (65536 bytes). A broken one is answered
  `limit_exceeded` with `data.limit` (`max_depth`, `max_keys`, `max_array_length`,
  `max_string_bytes`) and `data.value`.
- Over TCP (off by default) the first call must be `system.hello` with `token`; until then lines
  are limited to 16 KiB. A wrong token closes the connection and backs the address off.
- A connection is closed, after an error line naming the limit, when a request takes longer than
  `request_timeout_s` to arrive, after `idle_timeout_s` without traffic, or (TCP) without a hello
  within `auth_timeout_s`; and at once when more than `max_client_queue_bytes` of replies and
  events wait unread. Every limit, its default and config key: `docs/security.md`.
- Images never travel inside JSON: results are files in the session folder; `session.read`
  returns them in base64 chunks.
- `session.read`, `pipeline.refocus` and `aperture.evaluate` read files a client names: the daemon
  answers them from a pool of two worker threads, not from the threads that serve the sockets, so
  a slow disk or a large read delays only the connection that asked. They stay synchronous on the
  wire (one request, one reply with the result); that connection's next requests are read once the
  reply is queued, so replies keep their order. Long work (captures, `pipeline.run`,
  `aperture.optimize`) is a job: the reply carries a job id.

Example:

```
→ {"jsonrpc":"2.0","id":1,"method":"capture.start","params":{"mode":"sweep","params":{"z_min_m":0.4}}}
← {"jsonrpc":"2.0","id":1,"result":{"job":"job-3","session":"20261213-101500-sweep-0003"}}
← {"jsonrpc":"2.0","method":"event.progress","params":{"job":"job-3","stage":"capturing","fraction":0.25}}
```

## States

`idle → armed → capturing → processing → idle`; `capturing ⇄ waiting_for_user` (a manual step);
`fault` (a device was lost; `system.status.fault` names it) from any state, back to `idle` once the
device reconnects; `capture.abort` returns to `idle` from any state.
""")
    L.append("## Methods\n")
    for name, m in schema["methods"].items():
        L.append(f"### `{name}`\n")
        L.append(m["summary"] + "\n")
        ps = m["params"]
        if "$ref" in ps:
            ps = schema["definitions"][ps["$ref"]]
        params_table(ps, L)
        L.append(f"Result: `{m['result']}`\n")
    L.append("## Capture modes (`params.params` of capture.plan / capture.start)\n")
    for mode, s in schema["capture_modes"].items():
        L.append(f"### mode `{mode}`\n")
        params_table(s, L)
    L.append("## Events\n")
    L.append("Subscribe with `events.subscribe`; each arrives as a notification `event.<kind>`.\n")
    L.append("| event | when | params |")
    L.append("|---|---|---|")
    for name, e in schema["events"].items():
        L.append(f"| `{name}` | {e['summary']} | `{e['params']}` |")
    L.append("")
    L.append("## Error codes\n")
    L.append("| code | name | meaning |")
    L.append("|---|---|---|")
    for code, e in schema["errors"].items():
        L.append(f"| {code} | `{e['name']}` | {e['summary']} |")
    L.append("")
    text = "\n".join(L)
    out = os.path.join(ROOT, "docs", "protocol.md")
    if "--check" in sys.argv:
        return 0 if open(out).read() == text else 1
    with open(out, "w") as f:
        f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
