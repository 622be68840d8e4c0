# Nightly incremental re-index: only new or changed files are read; rows of unchanged files are
# reused, rows of deleted files dropped; the new table replaces the old one atomically
# (_table.json). One pod, the DirectRunner on all its cores (--direct_num_workers=0). For a
# bigger archive point the same command at Dask or Flink (see deploy/README.md).
# Safety (README: Nightly job safety): an --input that matches nothing or cannot be listed
# fails the job (no --allow-empty here); a run that would drop more than 20% of the rows
# refuses to commit (rerun by hand with --prune after checking); two previous generations are
# kept for queries in flight and for rollback; _lock.json keeps a second writer out.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: mocap-nightly-index
  namespace: mocap
spec:
  schedule: "0 2 * * *"
  timeZone: "Etc/UTC"
  concurrencyPolicy: Forbid          # one writer per index directory
  startingDeadlineSeconds: 3600
  successfulJobsHistoryLimit: 3
  failedJobsHistoryLimit: 5
  jobTemplate:
    spec:
      backoffLimit: 2
      activeDeadlineSeconds: 21600
      template:
        spec:
          restartPolicy: Never
          containers:
            - name: index
              image: REGISTRY/mocap-retrieval:0.1.0
              command:
                - mocap-retrieval
                - index
                - --incremental
                - --input=/data/mocap/**
                - --labels=/data/mocap/manifest.csv
                - --output=/data/index
                - --max-delete-fraction=0.2
                - --keep-generations=2
                - --direct_running_mode=multi_processing
                - --direct_num_workers=0
              resources:
                requests: {cpu: "4", memory: 8Gi}
                limits: {memory: 8Gi}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: mocap-data}
