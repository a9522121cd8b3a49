"""``python -m twin.anatomy``: regenerate the shipped default patient and its tet mesh."""

import time

from twin.anatomy.defaults import DEFAULT_PATIENT_PATH, DEFAULT_TETS_PATH, write_default_files

if __name__ == "__main__":
    t0 = time.perf_counter()
    p, v = write_default_files()
    print(
        f"{DEFAULT_PATIENT_PATH}: {len(p.liver.vertices)} liver vertices, "
        f"{len(p.tumours)} tumours, "
        f"{len(p.vessels)} vessels; {DEFAULT_TETS_PATH}: {len(v.nodes)} nodes, {len(v.tets)} tets "
        f"({time.perf_counter() - t0:.1f} s)"
    )
