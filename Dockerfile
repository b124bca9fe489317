FROM python:3.11-slim
# Headless OpenGL for MuJoCo's offscreen renderer; jemalloc for training and planning (models/allocator.py).
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libjemalloc2 \
    && rm -rf /var/lib/apt/lists/*
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
# CPU build of torch by default; pass --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124 for GPU workers.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --no-cache-dir torch==2.13.0 --index-url ${TORCH_INDEX}
WORKDIR /app
COPY pyproject.toml README.md constraints.txt ./
COPY backend backend
COPY models models
COPY sim sim
COPY frontend frontend
COPY migrations migrations
RUN pip install --no-cache-dir -c constraints.txt .
EXPOSE 8000
CMD ["request3d", "serve", "--host", "0.0.0.0"]
