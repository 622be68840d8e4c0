# syntax=docker/dockerfile:1
# Dataflow Flex Template launcher image: runs deploy/dataflow/launcher.py, which turns the
# template parameters into `mocap-retrieval <COMMAND> ... --runner=DataflowRunner`. The Dataflow
# workers run the SDK image built from deploy/Dockerfile (SDK_IMAGE, or the
# sdk_container_image parameter at launch).
#
# One image per subcommand, from the repository root:
#   docker build -f deploy/dataflow/Dockerfile --build-arg COMMAND=index --build-arg SDK_IMAGE="$IMAGE" -t "$LAUNCHER_IMAGE-index" .
#   docker build -f deploy/dataflow/Dockerfile --build-arg COMMAND=query --build-arg SDK_IMAGE="$IMAGE" -t "$LAUNCHER_IMAGE-query" .

FROM gcr.io/dataflow-templates-base/python311-template-launcher-base
ARG COMMAND=index
ARG SDK_IMAGE=""
WORKDIR /template/src
COPY . .
# The launcher only builds and submits the pipeline; its Beam must be the workers' Beam.
RUN pip install --no-cache-dir . "apache-beam[gcp]==2.78.0" \
 && cp deploy/dataflow/launcher.py /template/launcher.py
ENV FLEX_TEMPLATE_PYTHON_PY_FILE=/template/launcher.py
ENV MOCAP_RETRIEVAL_COMMAND=${COMMAND}
ENV MOCAP_RETRIEVAL_SDK_IMAGE=${SDK_IMAGE}
