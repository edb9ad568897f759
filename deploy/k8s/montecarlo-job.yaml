# One Monte Carlo study as a Kubernetes Indexed Job: pod k of SHARDS simulates shard k
# (`quadbatch run --shard k/SHARDS`, k = JOB_COMPLETION_INDEX), the k-th contiguous slice of the
# drone indices, into OUT/shard-k on a shared volume; the merge (the suspended CronJob below,
# used as a template) combines OUT/shard-0 .. OUT/shard-(SHARDS-1) into OUT/merged:
#
#   kubectl apply -f deploy/k8s/montecarlo-job.yaml
#   kubectl wait --for=condition=complete job/quadbatch-mc --timeout=2h
#   kubectl create job quadbatch-mc-merge-1 --from=cronjob/quadbatch-mc-merge
#
# Settings, the same in both containers (the merge needs SHARDS and OUT): SHARDS, which must
# equal `completions` and `parallelism`; SCENARIO; OUT; DRONES and SEED (empty: the scenario's
# sim.drones and sim.seed); BACKEND, pinned to cpu: every shard of a study must use the same
# engine, and `auto` on a cluster mixing GPU and CPU nodes gives shards different engines, which
# the merge refuses. For GPUs set BACKEND=gpu and add `nvidia.com/gpu: 1` to the limits.
# Each index is retried on its own (backoffLimitPerIndex, Kubernetes >= 1.29); if one still
# fails the Job ends Failed, the merge fails naming the missing shard, and after fixing the cause
# `kubectl delete job quadbatch-mc` and apply again (every shard reruns, --overwrite).
#
# The image must hold the quadbatch binary on PATH and the scenario (build one FROM rust with
# `cargo install --path .`). Tag each build (here 0.1.0, the crate's version) and use that tag
# in both places: with a moving tag such as `latest` Kubernetes pulls on every pod start
# (imagePullPolicy defaults to Always for it), so the shards of one study could run different
# builds. The claim `quadbatch-results` must be ReadWriteMany so every pod sees the same folder.
apiVersion: batch/v1
kind: Job
metadata:
  name: quadbatch-mc
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 16
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: quadbatch:0.1.0
          imagePullPolicy: IfNotPresent
          env:
            - name: SHARDS
              value: "16"
            - name: SCENARIO
              value: /scenarios/robustness_f450.toml
            - name: OUT
              value: /results/study
            - name: DRONES
              value: ""
            - name: SEED
              value: ""
            - name: BACKEND
              value: cpu
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -eu
              set -- run "$SCENARIO" --out "$OUT/shard-$JOB_COMPLETION_INDEX" \
                --shard "$JOB_COMPLETION_INDEX/$SHARDS" --backend "$BACKEND" --overwrite
              if [ -n "$DRONES" ]; then set -- "$@" --drones "$DRONES"; fi
              if [ -n "$SEED" ]; then set -- "$@" --seed "$SEED"; fi
              exec quadbatch "$@"
          resources:
            # The CPU limit is what the pod's threads follow (Rust reads the cgroup quota), so
            # it equals the request.
            requests:
              cpu: "8"
              memory: 8Gi
            limits:
              cpu: "8"
              memory: 8Gi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: quadbatch-results
---
# The merge, run once `quadbatch-mc` has ended: summary.json equals the unsharded run's byte for
# byte. The shard folders are named one by one (not globbed), so stale folders of an earlier
# study with more shards are never taken, and a missing one is reported by name.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: quadbatch-mc-merge
spec:
  schedule: "0 0 31 2 *" # never by itself: run with `kubectl create job --from=cronjob/...`
  suspend: true
  jobTemplate:
    spec:
      backoffLimit: 0
      template:
        spec:
          restartPolicy: Never
          containers:
            - name: merge
              image: quadbatch:0.1.0
              imagePullPolicy: IfNotPresent
              env:
                - name: SHARDS
                  value: "16"
                - name: OUT
                  value: /results/study
              command: ["/bin/sh", "-c"]
              args:
                - |
                  set -eu
                  k=$SHARDS
                  set --
                  while [ "$k" -gt 0 ]; do k=$((k - 1)); set -- "$OUT/shard-$k" "$@"; done
                  exec quadbatch merge "$OUT/merged" "$@" --overwrite
              volumeMounts:
                - name: results
                  mountPath: /results
          volumes:
            - name: results
              persistentVolumeClaim:
                claimName: quadbatch-results
