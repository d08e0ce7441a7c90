"""A Rerun recording read back (shared by the test modules)."""

from collections import defaultdict

from rerun.chunk import RrdReader


def read_rrd(path):
    """entity path -> {"rows": temporal row count, "static": bool, "columns": set,
    "values": list of temporal Scalars rows, "samples": list of sample indices}."""
    out = defaultdict(lambda: {"rows": 0, "static": False, "columns": set(), "values": [],
                               "samples": []})
    for chunk in RrdReader(str(path)).stream().to_chunks():
        e = out[chunk.entity_path]
        batch = chunk.to_record_batch()
        e["columns"] |= set(batch.schema.names)
        if chunk.is_static:
            e["static"] = True
            continue
        e["rows"] += batch.num_rows
        if "sample" in batch.schema.names:
            e["samples"] += batch.column("sample").to_pylist()
        if "Scalars:scalars" in batch.schema.names:
            e["values"] += batch.column("Scalars:scalars").to_pylist()
    return out
