"""Checks a ROS map_server map pair without a YAML library: the keys relax writes, and a PGM
whose header matches the size and whose pixels use only the three map_server values."""


def assert_map_files(yaml_path):
    text = yaml_path.read_text()
    keys = {}
    for line in text.splitlines():
        if ":" in line and not line.lstrip().startswith("#"):
            k, v = line.split(":", 1)
            keys[k.strip()] = v.strip()
    for k in ("image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate"):
        assert k in keys, f"{yaml_path}: no `{k}`:\n{text}"
    assert float(keys["resolution"]) == 0.05, keys
    pgm = yaml_path.parent / keys["image"]
    data = pgm.read_bytes()
    # P5 header: magic, width, height, maxval, then one byte per pixel.
    fields = []
    pos = 0
    while len(fields) < 4:
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        fields.append(data[pos:end])
        pos = end
    pos += 1
    assert fields[0] == b"P5", fields
    w, h = int(fields[1]), int(fields[2])
    pixels = data[pos:]
    assert len(pixels) == w * h, (len(pixels), w, h)
    assert set(pixels) <= {0, 205, 254}, sorted(set(pixels))[:10]
    assert 0 in set(pixels) and 254 in set(pixels), "the map has no occupied or no free cell"
