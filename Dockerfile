# The ABA services' images (see compose.yaml), three builds of this one file, none with torch:
#   aba:sim     EXTRAS="sim"             APT=Mesa's EGL  the simulator (MuJoCo renders through EGL
#                                                        with Mesa's software rasteriser)
#   aba:slim    EXTRAS="vision console"                  the detector, the matchers and the expert
#   aba:policy  EXTRAS="serve"                           the policy (OpenVINO, ONNX Runtime)
# deploy/images.sh builds them. The checkpoints are not in an image: compose mounts them, and the
# policy serves the exported networks in checkpoints/<task>/onnx/ (deploy/images.sh exports them
# with the host's torch). Versions: requirements.lock. CPU only.
# BASE: python:3.11-slim-bookworm from a registry, or, on a machine without one, the Debian rootfs
# deploy/images.sh makes with mmdebstrap (localhost/aba-base:bookworm). A package index that needs
# a CA the image lacks gets it as the build secret pip_ca (never stored in a layer).
ARG BASE=python:3.11-slim-bookworm
FROM ${BASE}

ARG APT=""
RUN if [ -n "$APT" ] && ! dpkg -s $APT >/dev/null 2>&1; then \
      apt-get update && apt-get install -y --no-install-recommends $APT && rm -rf /var/lib/apt/lists/*; fi
RUN python3 -m venv /opt/aba
ENV PATH=/opt/aba/bin:$PATH MUJOCO_GL=egl PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1

WORKDIR /app
# the dependencies first, pinned by the lock: a layer that code changes do not rebuild
ARG EXTRAS=""
COPY requirements.lock pyproject.toml deploy/requirements.py ./
RUN --mount=type=secret,id=pip_ca,required=false \
    if [ -s /run/secrets/pip_ca ]; then export PIP_CERT=/run/secrets/pip_ca; fi; \
    python3 requirements.py $EXTRAS > /tmp/requirements.txt \
 && pip install --no-compile -c requirements.lock -r /tmp/requirements.txt && rm /tmp/requirements.txt \
 && find /opt/aba/lib -depth -type d \( -name tests -o -name __pycache__ \) -path '*/site-packages/*' -exec rm -rf {} +

COPY README.md ./
COPY proto ./proto
COPY runtime ./runtime
COPY domain ./domain
COPY services ./services
COPY aba ./aba
COPY lab ./lab
RUN pip install --no-deps --no-build-isolation . && rm -rf build *.egg-info

# Default command: show the flags; compose.yaml gives each container its service.
CMD ["python", "-m", "aba", "--help"]
