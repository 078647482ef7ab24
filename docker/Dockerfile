# One image for every navctl role (router, learner, actors, pilot): the role is the command.
#   podman build -f docker/Dockerfile -t navctl .        (or docker build ...)
# BASE is any Debian-like image with Python 3.10+ and pip. Without a registry,
# make one from Debian's packages (docs/distributed.md, "Containers"):
#   debootstrap --variant=minbase --include=python3,python3-venv,python3-pip bookworm rootfs
#   tar -C rootfs -c . | podman import - navctl-base
#   podman build --build-arg BASE=localhost/navctl-base -f docker/Dockerfile -t navctl .
# TORCH_SPEC and TORCH_INDEX choose torch: the CPU build by default; for a GPU
# learner e.g. --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
ARG BASE=python:3.12-slim
FROM ${BASE}
ARG TORCH_SPEC="torch>=2.2,<3"
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# No OMP_NUM_THREADS here: navctl decides each process's threads from the
# container's CPU quota (cgroup cpu.max) and prints the decision.
ENV PYTHONUNBUFFERED=1 VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv \
 && pip install --no-cache-dir --index-url "$TORCH_INDEX" --extra-index-url https://pypi.org/simple "$TORCH_SPEC"
COPY . /tmp/navctl
# a regular (not editable) install: the shipped models travel as package data
RUN pip install --no-cache-dir /tmp/navctl && rm -rf /tmp/navctl && navctl models
WORKDIR /data
ENTRYPOINT ["navctl"]
