"""The client covers every operation of the OpenAPI document the daemon
serves: a new endpoint, request field or query parameter without client
support fails here."""

from __future__ import annotations

import inspect

from recoater_client import Recoater

METHODS = ("get", "post", "put", "delete", "patch")


def doc_operations(doc: dict) -> dict[tuple[str, str], dict]:
    out = {}
    for path, item in doc["paths"].items():
        for m in METHODS:
            if m in item:
                out[(m.upper(), path)] = item[m]
    return out


def body_schema(op: dict) -> str | None:
    """The components/schemas name of an operation's JSON body, if any."""
    content = op.get("requestBody", {}).get("content", {})
    schema = content.get("application/json", {}).get("schema")
    if schema is None:
        return None
    for s in [schema, *schema.get("oneOf", []), *schema.get("anyOf", [])]:
        ref = s.get("$ref", "")
        if ref.startswith("#/components/schemas/"):
            return ref.rsplit("/", 1)[1]
    return None


def python_name(param: str) -> str:
    """The keyword a query parameter takes in Python (`from` is reserved)."""
    return param + "_" if param in ("from", "class", "import", "global") else param


def test_every_operation_of_the_document_is_covered_and_nothing_else(client: Recoater) -> None:
    doc = client.openapi()
    ops = doc_operations(doc)
    covered = Recoater.operations()
    assert len(ops) >= 39, sorted(ops)

    missing = sorted(set(ops) - set(covered))
    assert not missing, f"operations of the daemon without client support: {missing}"
    stale = sorted(set(covered) - set(ops))
    assert not stale, f"client methods for operations the daemon does not have: {stale}"

    schemas = doc["components"]["schemas"]
    for key, op in ops.items():
        mine = covered[key]
        # The request body: the schema the method says it covers, every one
        # of its fields a keyword of the method.
        want = body_schema(op)
        assert mine["body"] == want, f"{key}: the client covers body {mine['body']}, the document has {want}"
        if want is not None:
            fields = set(schemas[want].get("properties", {}))
            absent = sorted(fields - set(mine["params"]))
            assert not absent, f"{key} ({mine['method']}): fields of {want} the client cannot send: {absent}"
        # Query parameters: the same set, each a keyword.
        query = {p["name"] for p in op.get("parameters", []) if p["in"] == "query"}
        assert set(mine["query"]) == query, f"{key}: query {sorted(query)} vs client {mine['query']}"
        for q in query:
            assert python_name(q) in mine["params"], f"{key}: no keyword for query parameter {q}"
        # Path parameters: one positional parameter each.
        n_path = sum(1 for p in op.get("parameters", []) if p["in"] == "path")
        assert len(mine["params"]) >= n_path, f"{key}: {mine}"


def test_every_covered_method_is_documented() -> None:
    for (method, path), mine in Recoater.operations().items():
        f = getattr(Recoater, mine["method"])
        assert inspect.getdoc(f), f"{method} {path}: {mine['method']} has no docstring"
