# Shared storage for the Kubernetes deployments (CronJob, Dask, Flink): the MoCap archive and
# the index live on one ReadWriteMany volume, mounted at /data in every pod that runs Python
# (job submitter, Dask workers, Beam SDK worker pool). With object storage instead
# (gs://, s3://), drop this volume and pass bucket paths; the pods then need credentials.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mocap-data
  namespace: mocap
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 500Gi
  # storageClassName: <an RWX class, e.g. filestore / efs / nfs>
