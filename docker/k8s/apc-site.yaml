# Kubernetes, as an option for a site (docs/deploy.md, "A site", "Kubernetes"): one StatefulSet per
# fleet shard, here shard "a" with two pods, apc-a-0 and apc-a-1, the two hosts of its pairs. Each pod is
# one host of the site: its Zenoh router (a container beside the fleet, meshed with the other pod's
# through the headless Service) and its fleet, `apc serve --site ... --host $(POD_NAME)`, primary for the
# controllers site.toml says it prefers and standby for the others'. More controllers: more shards (a
# StatefulSet and a site file each).
#
# The orchestrator places and restarts the processes; it does not decide who commands. Its leader
# election does not fence ("does not guarantee that only one client is acting as a leader"), and a pod
# that Kubernetes believes dead may still reach the plant (a partitioned node keeps running its pods).
# Who commands is the plant's epoch fence (apc_common/fence.py): a command of an older epoch is refused
# at the plant whatever runs where. So: no leader-election sidecar, no readiness gate on the role.
#
#   kubectl create namespace apc
#   kubectl -n apc create secret generic apc-zenoh --from-file=docker/zenoh/zenoh-router.json5 \
#       --from-file=docker/zenoh/credentials.txt --from-file=docker/zenoh/zenoh-service.json5
#   kubectl -n apc create configmap apc-site-a --from-file=site.toml=docker/k8s/site-a.toml
#   kubectl -n apc apply -f docker/k8s/apc-site.yaml
apiVersion: v1
kind: Service
metadata:
  name: apc-a
  labels: {app: apc-site, shard: a}
spec:
  clusterIP: None            # headless: apc-a-0.apc-a and apc-a-1.apc-a, each pod's own router
  publishNotReadyAddresses: true
  selector: {app: apc-site, shard: a}
  ports:
    - {name: zenoh, port: 7447, protocol: TCP}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: apc-a
spec:
  serviceName: apc-a
  replicas: 2                # the two halves of each pair of this shard
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app: apc-site, shard: a}
  template:
    metadata:
      labels: {app: apc-site, shard: a}
    spec:
      affinity:
        podAntiAffinity:     # never both halves of a pair on one node: a node's loss must leave one
          requiredDuringSchedulingIgnoredDuringExecution:
            - labelSelector:
                matchLabels: {app: apc-site, shard: a}
              topologyKey: kubernetes.io/hostname
      terminationGracePeriodSeconds: 20   # SIGTERM: the state retained and the logs closed
      containers:
        - name: zenoh-router
          image: eclipse/zenoh:1.10.2
          args: ["--config", "/etc/zenoh/zenoh-router.json5",
                 "--cfg", "connect/endpoints:[\"tcp/apc-a-0.apc-a:7447\",\"tcp/apc-a-1.apc-a:7447\"]"]
          ports:
            - {name: zenoh, containerPort: 7447, hostPort: 7447}   # the plants connect to every node's router
          volumeMounts:
            - {name: zenoh, mountPath: /etc/zenoh, readOnly: true}
          resources:         # Guaranteed QoS: requests equal limits
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 256Mi}
        - name: fleet
          image: apc-service:latest
          args: ["serve", "--site", "/etc/apc/site.toml", "--host", "$(POD_NAME)"]
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
          volumeMounts:
            - {name: site, mountPath: /etc/apc/site.toml, subPath: site.toml, readOnly: true}
            - {name: zenoh, mountPath: /etc/apc/zenoh-service.json5, subPath: zenoh-service.json5, readOnly: true}
            - {name: state, mountPath: /var/lib/apc}
          securityContext:
            readOnlyRootFilesystem: true
            runAsUser: 10001
            runAsGroup: 10001
          resources:         # Guaranteed QoS with a whole CPU: with the kubelet's static CPU manager
            requests: {cpu: "2", memory: 2Gi}    # policy the scan workers get cores of their own (jitter)
            limits: {cpu: "2", memory: 2Gi}
      securityContext:
        fsGroup: 10001
      volumes:
        - name: site
          configMap: {name: apc-site-a}
        - name: zenoh
          secret: {secretName: apc-zenoh}
  volumeClaimTemplates:
    - metadata:
        name: state          # the retained state and event logs: a local volume on the pod's node
      spec:
        accessModes: ["ReadWriteOnce"]
        storageClassName: local-storage   # a local PersistentVolume (fsync is the reply's promise), not a network share
        resources:
          requests: {storage: 1Gi}
