# Submits the nightly incremental index to Flink through the Beam job server (flink-cluster.yaml).
# The submitting pod waits for the Flink job and then commits the tables, so it mounts /data.
apiVersion: batch/v1
kind: Job
metadata:
  name: mocap-index-flink
  namespace: mocap
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: submit
          image: REGISTRY/mocap-retrieval:0.1.0
          command:
            - mocap-retrieval
            - index
            - --incremental
            - --input=/data/mocap/**
            - --labels=/data/mocap/manifest.csv
            - --output=/data/index
            - --runner=PortableRunner
            - --job_endpoint=beam-flink-job-server:8099
            - --artifact_endpoint=beam-flink-job-server:8098
            - --environment_type=EXTERNAL
            - --environment_config=localhost:50000
            - --parallelism=16
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: mocap-data}
