# One image for every ABA service (see compose.yaml). CPU-only; MuJoCo renders offscreen through
# EGL with Mesa's software rasteriser.
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY aba ./aba
COPY runtime ./runtime
COPY domain ./domain
COPY lab ./lab
COPY proto ./proto
COPY services ./services
COPY checkpoints ./checkpoints
RUN pip install --no-cache-dir .

ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
# Default command: show the flags; compose.yaml gives each container its service.
CMD ["python", "-m", "aba", "--help"]
