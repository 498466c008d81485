# The capture environment: MediaPipe face mesh for the markerless lip tracker.
#
# mediapipe==0.10.21 ships its face-landmark models inside the wheel (later releases download
# them at run time, which a machine without internet access cannot do) and pins numpy<2 and
# protobuf<5, so it cannot share .venv (numpy 2, protobuf 7).  The tracker runs as a
# subprocess in this venv: server/mouthpiece/video/_mediapipe_worker.py, which imports only
# mediapipe, cv2 and numpy.
#
#   make -f mk/capture.mk capture-env      (or `make capture-env` where the Makefile includes this file)
#
# Exact versions (pip freeze of a working environment), so that the venv is reproducible.
PYTHON        ?= python3
CAPTURE_VENV  := .venv-capture
CAPTURE_STAMP := $(CAPTURE_VENV)/.installed
CAPTURE_PINS  := mediapipe==0.10.21 numpy==1.26.4 protobuf==4.25.9 opencv-python-headless==4.11.0.86 \
  opencv-contrib-python==4.11.0.86 av==18.1.1 scipy==1.17.1 absl-py==2.5.1 attrs==26.1.0 cffi==2.1.1 \
  contourpy==1.3.3 cycler==0.12.1 flatbuffers==25.12.19 fonttools==4.69.1 jax==0.7.1 jaxlib==0.7.1 \
  kiwisolver==1.5.1 matplotlib==3.11.2 ml_dtypes==0.5.4 opt_einsum==3.4.0 packaging==26.4 pillow==13.0.0 \
  pycparser==3.12 pyparsing==3.3.3 python-dateutil==4.0.0 sentencepiece==0.2.3 sounddevice==0.5.6 \
  tzdata==2026.6

# MediaPipe's canonical face model (the frame every face is frontalised into) is not in the
# Python wheel; the npm package @mediapipe/face_mesh ships it.  The tracker reads it from
# client/node_modules when the client is installed, else from $(FACE_MESH_DIR), unpacked here.
FACE_MESH_PKG := @mediapipe/face_mesh@0.4.1657299874
FACE_MESH_DIR := $(CAPTURE_VENV)/face_mesh

.PHONY: capture-env

$(FACE_MESH_DIR)/package/face_mesh_solution_packed_assets.data:
	mkdir -p $(FACE_MESH_DIR)
	cd $(FACE_MESH_DIR) && npm pack --silent $(FACE_MESH_PKG) >/dev/null && tar xzf mediapipe-face_mesh-*.tgz && rm -f mediapipe-face_mesh-*.tgz

$(CAPTURE_STAMP): mk/capture.mk
	$(PYTHON) -m venv $(CAPTURE_VENV)
	$(CAPTURE_VENV)/bin/pip install --quiet --upgrade pip
	$(CAPTURE_VENV)/bin/pip install --quiet $(CAPTURE_PINS)
	$(CAPTURE_VENV)/bin/python -c "import mediapipe, cv2, numpy; mediapipe.solutions.face_mesh.FaceMesh(static_image_mode=True).close()"
	touch $@

capture-env: $(CAPTURE_STAMP) $(FACE_MESH_DIR)/package/face_mesh_solution_packed_assets.data
