# Submits the index job to the DaskCluster of dask-cluster.yaml (service mocap-dask-scheduler).
# The submitting pod waits for the job and then commits the tables, so it mounts /data too.
# --dask_npartitions: the DaskRunner does not redistribute at Reshuffle, so the parallelism is
# the partitions of the --input patterns: pass one --input per subfolder (see deploy/README.md).
apiVersion: batch/v1
kind: Job
metadata:
  name: mocap-index-dask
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
            - --input=/data/mocap/cmu/**
            - --input=/data/mocap/hdm05/**
            - --input=/data/mocap/utd_mhad/**
            - --input=/data/mocap/c3d/**
            - --labels=/data/mocap/manifest.csv
            - --output=/data/index
            - --runner=apache_beam.runners.dask.dask_runner.DaskRunner
            - --dask_client_address=tcp://mocap-dask-scheduler:8786
            - --dask_npartitions=8
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: mocap-data}
