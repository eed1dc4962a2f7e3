# A RayCluster for the racing platform (KubeRay >= 1.5.1 for token authentication).
# The head runs no trials (num-cpus 0); `sim` workers run training and evaluations; exactly one
# `arena` worker, pinned to the arena PC's node, carries the custom resource {"arena": 1}, so
# flight sessions run there and never overlap. Storage is a shared volume (or s3:// / gs://).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: racing
spec:
  rayVersion: "2.60.0"
  authOptions:
    mode: token
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
    template:
      spec:
        containers:
          - name: ray-head
            image: registry.example.com/racing-platform:latest
            env:
              - {name: RACING_STORAGE, value: /data/racing}
            resources:
              limits: {cpu: "2", memory: 8Gi}
            volumeMounts:
              - {name: storage, mountPath: /data/racing}
        volumes:
          - name: storage
            persistentVolumeClaim: {claimName: racing-storage}
  workerGroupSpecs:
    - groupName: sim
      replicas: 2
      minReplicas: 0
      maxReplicas: 32
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: registry.example.com/racing-platform:latest
              env:
                - {name: RACING_STORAGE, value: /data/racing}
              resources:
                limits: {cpu: "8", memory: 16Gi}
              volumeMounts:
                - {name: storage, mountPath: /data/racing}
          volumes:
            - name: storage
              persistentVolumeClaim: {claimName: racing-storage}
    - groupName: arena
      replicas: 1
      minReplicas: 1
      maxReplicas: 1
      rayStartParams:
        resources: '"{\"arena\": 1}"'
      template:
        spec:
          nodeSelector:
            lab/arena: "true"
          hostNetwork: true          # MAVLink over UDP to the drone and the motion-capture system
          containers:
            - name: ray-arena
              image: registry.example.com/racing-platform:latest
              env:
                - {name: RACING_STORAGE, value: /data/racing}
              resources:
                limits: {cpu: "4", memory: 8Gi}
              volumeMounts:
                - {name: storage, mountPath: /data/racing}
          volumes:
            - name: storage
              persistentVolumeClaim: {claimName: racing-storage}
