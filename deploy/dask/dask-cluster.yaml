# A Dask cluster for the DaskRunner (dask-kubernetes operator, CRD kubernetes.dask.org/v1).
# Scheduler and workers run the mocap-retrieval image (deploy/Dockerfile): the workers unpickle
# and run the pipeline's DoFns, so they need the package, and dask/distributed must be the
# same versions as in the submitting pod (use the same image for both).
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: mocap-dask
  namespace: mocap
spec:
  worker:
    replicas: 8
    spec:
      containers:
        - name: worker
          image: REGISTRY/mocap-retrieval:0.1.0
          imagePullPolicy: IfNotPresent
          # one thread per worker process: the DoFns are Python/numpy and hold the GIL
          command: ["dask", "worker", "--name", "$(DASK_WORKER_NAME)", "--nthreads", "1", "--dashboard", "--dashboard-address", "8788"]
          ports:
            - {name: http-dashboard, containerPort: 8788, protocol: TCP}
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: mocap-data}
  scheduler:
    spec:
      containers:
        - name: scheduler
          image: REGISTRY/mocap-retrieval:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dask", "scheduler"]
          ports:
            - {name: tcp-comm, containerPort: 8786, protocol: TCP}
            - {name: http-dashboard, containerPort: 8787, protocol: TCP}
          readinessProbe:
            httpGet: {port: http-dashboard, path: /health}
            initialDelaySeconds: 5
            periodSeconds: 10
          livenessProbe:
            httpGet: {port: http-dashboard, path: /health}
            initialDelaySeconds: 15
            periodSeconds: 20
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: mocap-dask
        dask.org/component: scheduler
      ports:
        - {name: tcp-comm, protocol: TCP, port: 8786, targetPort: tcp-comm}
        - {name: http-dashboard, protocol: TCP, port: 8787, targetPort: http-dashboard}
