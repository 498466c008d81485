"""MediaPipe face-mesh worker: VIDEO -> OUT.npz with 468 3-D landmarks per frame.

Runs inside the capture environment (.venv-capture: mediapipe==0.10.21, numpy<2), started as a
subprocess by ``mouthpiece.video.mediapipe_tracker``; it imports only mediapipe, cv2, av and
numpy -- never the ``mouthpiece`` package, whose environment it does not share.

    .venv-capture/bin/python _mediapipe_worker.py VIDEO OUT.npz [--upscale-below 320]

OUT.npz holds ``landmarks`` float32 (n_frames, 468, 3) in pixels (x right, y down, z towards
the camera negative, in the same pixel scale as x), NaN for frames without a face; ``times``
(n_frames,) s; ``fps``, ``width``, ``height``.  Exit status 0 on success, 2 with a message on
stderr when the video cannot be read.
"""

from __future__ import annotations

import argparse
import sys

N_LANDMARKS = 468


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("video")
    parser.add_argument("out")
    parser.add_argument("--upscale-below", type=int, default=320,
                        help="frames whose short side is smaller are upscaled to it before detection")
    parser.add_argument("--min-confidence", type=float, default=0.5)
    args = parser.parse_args(argv)

    import av
    import cv2
    import mediapipe as mp
    import numpy as np

    try:
        container = av.open(args.video)
    except Exception as exc:  # noqa: BLE001 - report any decoder failure to the parent
        print(f"cannot read video file {args.video}: {exc}", file=sys.stderr)
        return 2
    with container:
        streams = [s for s in container.streams if s.type == "video"]
        if not streams:
            print(f"{args.video} has no video stream", file=sys.stderr)
            return 2
        stream = streams[0]
        stream.thread_type = "AUTO"
        rate = stream.average_rate or stream.guessed_rate
        fps = float(rate) if rate else 0.0
        rows, times = [], []
        width = height = 0
        with mp.solutions.face_mesh.FaceMesh(
            static_image_mode=False,
            max_num_faces=1,
            refine_landmarks=False,
            min_detection_confidence=args.min_confidence,
            min_tracking_confidence=args.min_confidence,
        ) as mesh:
            try:
                for k, frame in enumerate(container.decode(stream)):
                    rgb = frame.to_ndarray(format="rgb24")
                    height, width = rgb.shape[:2]
                    scale = max(1.0, args.upscale_below / min(height, width))
                    if scale > 1.0:
                        rgb = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
                    result = mesh.process(rgb)
                    points = np.full((N_LANDMARKS, 3), np.nan, np.float32)
                    if result.multi_face_landmarks:
                        marks = result.multi_face_landmarks[0].landmark
                        xyz = np.array([(m.x, m.y, m.z) for m in marks[:N_LANDMARKS]], np.float32)
                        points = xyz * np.array([width, height, width], np.float32)
                    rows.append(points)
                    times.append(float(frame.time) if frame.time is not None else k / (fps or 1.0))
            except av.error.FFmpegError as exc:
                print(f"{args.video}: video decoding failed after {len(rows)} frames: {exc}", file=sys.stderr)
                return 2
    if not rows:
        print(f"{args.video}: the video stream has no decodable frame", file=sys.stderr)
        return 2
    np.savez(args.out, landmarks=np.stack(rows), times=np.asarray(times), fps=fps, width=width, height=height)
    return 0


if __name__ == "__main__":
    sys.exit(main())
