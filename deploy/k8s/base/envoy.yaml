# Envoy as Picket's router: gRPC in on :8080, every request hashed on its
# x-swarm-id header to one policy pod (ring hash over the headless Service's
# addresses), so all ticks of a swarm reach the replica that holds its session.
# Readiness on :8081 (/ready: at least one policy pod healthy); the admin
# interface only on loopback.
admin:
  address:
    socket_address: { address: 127.0.0.1, port_value: 9901 }

static_resources:
  listeners:
    - name: grpc_ingress
      address:
        socket_address: { address: 0.0.0.0, port_value: 8080 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: grpc_ingress
                codec_type: HTTP2
                http2_protocol_options:
                  max_concurrent_streams: 1024
                # Streams (ActStream) live as long as the control loop.
                stream_idle_timeout: 300s
                route_config:
                  name: picket
                  virtual_hosts:
                    - name: picket
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          route:
                            cluster: picket_policy
                            # No route timeout (it would cut ActStream); the
                            # client's grpc-timeout is honoured instead.
                            timeout: 0s
                            max_stream_duration:
                              grpc_timeout_header_max: 0s
                            hash_policy:
                              # The routing key. A request without the header
                              # gets no hash and goes to a random pod: clients
                              # must send it (sim-client and the Python
                              # example do; the service refuses a header that
                              # disagrees with the body's swarm_id).
                              - header:
                                  header_name: x-swarm-id
                                terminal: true
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router

    - name: readiness
      address:
        socket_address: { address: 0.0.0.0, port_value: 8081 }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: readiness
                codec_type: AUTO
                route_config:
                  name: readiness
                  virtual_hosts:
                    - name: readiness
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/" }
                          direct_response: { status: 404 }
                http_filters:
                  - name: envoy.filters.http.health_check
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.health_check.v3.HealthCheck
                      pass_through_mode: false
                      headers:
                        - name: ":path"
                          string_match: { exact: /ready }
                      cluster_min_healthy_percentages:
                        picket_policy: { value: 1.0 }
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router

  clusters:
    - name: picket_policy
      # Every A record of the headless Service is a host. The short name
      # resolves through the pod's search domains to this namespace's Service.
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      dns_refresh_rate: 5s
      respect_dns_ttl: false
      connect_timeout: 1s
      lb_policy: RING_HASH
      ring_hash_lb_config:
        hash_function: XX_HASH
        minimum_ring_size: 1024
        maximum_ring_size: 8192
      # A pod joining or leaving the ring (scaling, a failed health check)
      # moves only the swarms hashed to the ring points it gains or loses:
      # about 1/N of them. No panic routing: with every pod unhealthy Envoy
      # answers UNAVAILABLE instead of spraying swarms over sick pods.
      common_lb_config:
        healthy_panic_threshold: { value: 0.0 }
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              max_concurrent_streams: 1024
      health_checks:
        - timeout: 2s
          interval: 5s
          unhealthy_threshold: 2
          healthy_threshold: 1
          grpc_health_check:
            service_name: picket.policy.v1.PolicyService
      load_assignment:
        cluster_name: picket_policy
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: { address: picket-policy, port_value: 50051 }
