# One Monte Carlo study as a Kubernetes Indexed Job: pod k of M simulates the k-th contiguous
# slice of the drone indices (`quadbatch run --shard k/M`, k = JOB_COMPLETION_INDEX) into its own
# folder on a shared volume; the merge Job below combines them once every shard has completed:
#
#   kubectl apply -f deploy/k8s/montecarlo-job.yaml        # the shards
#   kubectl wait --for=condition=complete job/quadbatch-mc --timeout=2h
#   kubectl create job quadbatch-mc-merge --from=cronjob/quadbatch-mc-merge   # or apply the merge Job
#
# `completions` and `parallelism` are M; keep SHARDS equal to them. The image must hold the
# quadbatch binary and the scenario (build one FROM rust with `cargo install --path .`). The
# claim `quadbatch-results` must be ReadWriteMany so every pod sees the same folder.
apiVersion: batch/v1
kind: Job
metadata:
  name: quadbatch-mc
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimit: 4
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: quadbatch:latest
          env:
            - name: SHARDS
              value: "16"
            - name: SCENARIO
              value: /scenarios/robustness_f450.toml
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec quadbatch run "$SCENARIO"
              --out "/results/study/shard-$JOB_COMPLETION_INDEX"
              --shard "$JOB_COMPLETION_INDEX/$SHARDS"
              --backend auto --overwrite
          resources:
            requests:
              cpu: "8"
              memory: 8Gi
            # For a GPU node: nvidia.com/gpu: 1 (the backend then picks the adapter).
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: quadbatch-results
---
# Merge once `quadbatch-mc` is complete: summary.json equals the unsharded run's byte for byte.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: quadbatch-mc-merge
spec:
  schedule: "0 0 31 2 *" # never by itself: run with `kubectl create job --from=cronjob/...`
  suspend: true
  jobTemplate:
    spec:
      template:
        spec:
          restartPolicy: Never
          containers:
            - name: merge
              image: quadbatch:latest
              command: ["/bin/sh", "-c"]
              args:
                - exec quadbatch merge /results/study/merged /results/study/shard-* --overwrite
              volumeMounts:
                - name: results
                  mountPath: /results
          volumes:
            - name: results
              persistentVolumeClaim:
                claimName: quadbatch-results
