# One image for every navctl role (router, learner, actors, pilot): the role is the command.
#   docker build -f docker/Dockerfile -t navctl .
# The CPU build of torch keeps the image small; for a GPU learner build with
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124
FROM python:3.12-slim
ARG TORCH_SPEC="torch>=2.2,<3"
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1
WORKDIR /opt/navctl
RUN pip install --no-cache-dir --index-url "$TORCH_INDEX" "$TORCH_SPEC"
COPY . /opt/navctl
RUN pip install --no-cache-dir /opt/navctl && rm -rf /opt/navctl/.git
WORKDIR /data
ENTRYPOINT ["navctl"]
