"""Read a Rerun ``.rrd`` back for tests: entity paths, scalar values per step, image sizes,
depth images (rerun-sdk 0.41's ``rerun.chunk.RrdReader``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# rerun's ChannelDatatype enum values (rerun.encodings.ChannelDatatype in 0.41)
_DTYPES = {6: np.uint8, 7: np.int8, 8: np.uint16, 9: np.int16, 10: np.uint32, 11: np.int32,
           12: np.uint64, 13: np.int64, 33: np.float16, 34: np.float32, 35: np.float64}


@dataclass
class Recording:
    batches: dict[str, list]  # entity path → list of pyarrow RecordBatches
    has_blueprint: bool

    @property
    def entities(self) -> set[str]:
        return set(self.batches)

    def _column(self, entity: str, column: str) -> list[tuple[int | None, object]]:
        rows = []
        for rb in self.batches.get(entity, []):
            if column not in rb.schema.names:
                continue
            steps = rb.column("step").to_pylist() if "step" in rb.schema.names else [None] * rb.num_rows
            rows += list(zip(steps, rb.column(column).to_pylist(), strict=True))
        return rows

    def scalars(self, entity: str) -> dict[int | None, float]:
        """step → value of a Scalars entity (the last one logged at a step)."""
        return {s: v[0] for s, v in self._column(entity, "Scalars:scalars") if v}

    def scalar_list(self, entity: str) -> list[tuple[int | None, float]]:
        return [(s, v[0]) for s, v in self._column(entity, "Scalars:scalars") if v]

    def encoded_images(self, entity: str) -> list[bytes]:
        """The blobs (e.g. JPEG bytes) of each EncodedImage logged at ``entity``."""
        return [bytes(b[0]) for _, b in self._column(entity, "EncodedImage:blob") if b]

    def image_sizes(self, entity: str) -> list[tuple[int, int, int]]:
        """(H, W, channels) of each Image or EncodedImage (decoded) logged at ``entity``."""
        import cv2

        out = [cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED).shape
               for b in self.encoded_images(entity)]
        out = [(s[0], s[1], s[2] if len(s) > 2 else 1) for s in out]
        fmts = self._column(entity, "Image:format")
        bufs = self._column(entity, "Image:buffer")
        for (_, fmt), (_, buf) in zip(fmts, bufs, strict=True):
            f = fmt[0]
            n = len(buf[0])
            out.append((f["height"], f["width"], n // (f["height"] * f["width"])))
        return out

    def depth_images(self, entity: str) -> list[np.ndarray]:
        """Each DepthImage logged at ``entity``, in metres (float64; divided by its ``meter``)."""
        out = []
        fmts = self._column(entity, "DepthImage:format")
        bufs = self._column(entity, "DepthImage:buffer")
        meters = [m[0] if m else 1.0 for _, m in self._column(entity, "DepthImage:meter")]
        meters += [1.0] * (len(fmts) - len(meters))
        for (_, fmt), (_, buf), meter in zip(fmts, bufs, meters, strict=True):
            f = fmt[0]
            a = np.frombuffer(bytes(buf[0]), _DTYPES[f["channel_datatype"]])
            out.append(a.reshape(f["height"], f["width"]) / float(meter))
        return out


def read_rrd(path) -> Recording:
    from rerun.chunk import RrdReader

    r = RrdReader(str(path))
    batches: dict[str, list] = {}
    for c in r.stream().to_chunks():
        batches.setdefault(c.entity_path, []).append(c.to_record_batch())
    return Recording(batches=batches, has_blueprint=bool(r.blueprints()))
