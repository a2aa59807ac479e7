"""Transport-free trace capture: segment a state stream into feature traces (explicit and automatic).

    seg = Segmenter(CaptureConfig(), auto=True, feature="laptop")
    for sample in samples:                    # Sample(seq, time, q, dq, ee, objects)
        for segment in seg.push(sample):      # automatic: rest -> motion -> rest
            trace = make_trace(segment, seg.config, name="0001-laptop")
    seg.record(v0=1.0, vn=0.0); ...; trace = make_trace(seg.stop(), seg.config, "0002-laptop")
"""

from ferl.capture.resample import SPACES, CaptureError, arc_length, moving_mask, resample_path, trim_still
from ferl.capture.segmentation import CaptureConfig, Gap, GapDetector, Sample, Segment, Segmenter, make_trace

__all__ = [
    "SPACES", "CaptureConfig", "CaptureError", "Gap", "GapDetector", "Sample", "Segment", "Segmenter", "arc_length",
    "make_trace", "moving_mask", "resample_path", "trim_still",
]
