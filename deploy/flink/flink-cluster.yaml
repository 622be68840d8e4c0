# Flink session cluster for the Beam Python SDK (Flink Kubernetes operator, flink.apache.org/v1beta1),
# plus Beam's Flink job server, which turns a portable Beam pipeline into a Flink job.
#
#   submitter pod --(PortableRunner, :8099/:8098)--> beam-flink-job-server --(REST :8081)--> Flink
#   each TaskManager pod: flink-main-container + beam-worker-pool sidecar (our image, --worker_pool,
#   :50000), reached as --environment_type=EXTERNAL --environment_config=localhost:50000
#
# Flink and job server versions must match (Beam 2.78 publishes job servers for Flink 1.19,
# 1.20, 2.0-2.2). /data (the PVC of deploy/k8s/storage.yaml) is mounted in the job server,
# the Flink containers and the worker pool: input/output paths and Beam's staged artifacts
# (/data/beam-artifacts) must be readable at the same path everywhere.
apiVersion: flink.apache.org/v1beta1
kind: FlinkDeployment
metadata:
  name: mocap-flink
  namespace: mocap
spec:
  image: flink:1.19
  flinkVersion: v1_19
  serviceAccount: flink
  flinkConfiguration:
    taskmanager.numberOfTaskSlots: "4"
    execution.runtime-mode: BATCH
  jobManager:
    resource: {memory: "2048m", cpu: 1}
  # both JobManager and TaskManagers: the shared volume
  podTemplate:
    spec:
      containers:
        - name: flink-main-container
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: mocap-data}
  # merged into the pod template above, TaskManagers only: the SDK worker pool sidecar
  taskManager:
    replicas: 4
    resource: {memory: "4096m", cpu: 1}
    podTemplate:
      spec:
        containers:
          - name: beam-worker-pool
            image: REGISTRY/mocap-retrieval:0.1.0
            args: ["--worker_pool"]          # Beam's boot entrypoint in worker-pool mode
            ports:
              - {name: beam-pool, containerPort: 50000}
            resources:
              requests: {cpu: "4", memory: 8Gi}
              limits: {memory: 8Gi}
            volumeMounts:
              - {name: data, mountPath: /data}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: beam-flink-job-server
  namespace: mocap
spec:
  replicas: 1
  selector:
    matchLabels: {app: beam-flink-job-server}
  template:
    metadata:
      labels: {app: beam-flink-job-server}
    spec:
      containers:
        - name: job-server
          image: apache/beam_flink1.19_job_server:2.78.0
          args:
            - --flink-master=mocap-flink-rest:8081
            - --job-host=0.0.0.0
            - --job-port=8099
            - --artifact-port=8098
            - --expansion-port=8097
            - --artifacts-dir=/data/beam-artifacts
          ports:
            - {name: job, containerPort: 8099}
            - {name: artifact, containerPort: 8098}
            - {name: expansion, containerPort: 8097}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: mocap-data}
---
apiVersion: v1
kind: Service
metadata:
  name: beam-flink-job-server
  namespace: mocap
spec:
  selector: {app: beam-flink-job-server}
  ports:
    - {name: job, port: 8099, targetPort: job}
    - {name: artifact, port: 8098, targetPort: artifact}
    - {name: expansion, port: 8097, targetPort: expansion}
