"""Airflow DAG: the nightly incremental re-index, as one Kubernetes pod running the
mocap-retrieval image (deploy/Dockerfile) on the shared volume of deploy/k8s/storage.yaml.

Needs apache-airflow-providers-cncf-kubernetes. INDEX_COMMAND is the same command as the
CronJob in deploy/k8s/cronjob-nightly-index.yaml (tests/test_deploy.py checks that the CLI
accepts it); to run on Dataflow instead, append the Beam options of deploy/README.md
(--runner=DataflowRunner --project ... --sdk_container_image=...) and drop the volume.
"""

from __future__ import annotations

import pendulum
from airflow import DAG
from airflow.providers.cncf.kubernetes.operators.pod import KubernetesPodOperator
from kubernetes.client import models as k8s

IMAGE = "REGISTRY/mocap-retrieval:0.1.0"
INDEX_COMMAND = [
    "mocap-retrieval",
    "index",
    "--incremental",
    "--input=/data/mocap/**",
    "--labels=/data/mocap/manifest.csv",
    "--output=/data/index",
    "--max-delete-fraction=0.2",  # README: Nightly job safety (same command as the CronJob)
    "--keep-generations=2",
    "--direct_running_mode=multi_processing",
    "--direct_num_workers=0",
]

with DAG(
    dag_id="mocap_nightly_index",
    schedule="0 2 * * *",
    start_date=pendulum.datetime(2026, 1, 1, tz="UTC"),
    catchup=False,
    max_active_runs=1,  # one writer per index directory
    tags=["mocap-retrieval"],
) as dag:
    KubernetesPodOperator(
        task_id="incremental_index",
        name="mocap-nightly-index",
        namespace="mocap",
        image=IMAGE,
        cmds=INDEX_COMMAND[:1],
        arguments=INDEX_COMMAND[1:],
        volumes=[k8s.V1Volume(name="data", persistent_volume_claim=k8s.V1PersistentVolumeClaimVolumeSource(claim_name="mocap-data"))],
        volume_mounts=[k8s.V1VolumeMount(name="data", mount_path="/data")],
        container_resources=k8s.V1ResourceRequirements(requests={"cpu": "4", "memory": "8Gi"}, limits={"memory": "8Gi"}),
        get_logs=True,
        on_finish_action="delete_pod",
        retries=1,
    )
