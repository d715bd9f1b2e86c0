//! Security of the admin API and the listeners: calls without or with a
//! wrong token are refused, each listener serves only its own API, TLS
//! works on both, message and upload sizes are bounded, and overload
//! answers RESOURCE_EXHAUSTED instead of queueing without bound.

use std::time::Duration;

use proto::admin::v1 as admin;
use proto::admin::v1::policy_admin_client::PolicyAdminClient;
use proto::policy::v1::policy_service_client::PolicyServiceClient;
use service::config::ServiceConfig;
use tests::{
    admin_request, request, sim_ticks, start, start_with_admin, write_checkpoint, TempDir,
};
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};
use tonic::Code;

/// A test CA and a localhost certificate it signed (100 years; made with openssl).
const CA_PEM: &str = "-----BEGIN CERTIFICATE-----
MIIBmTCCAT+gAwIBAgIUJdZ0ktAz+QIItRq9k5VGJ4ucaqIwCgYIKoZIzj0EAwIw
GTEXMBUGA1UEAwwOUGlja2V0IHRlc3QgQ0EwIBcNMjYxMjE0MDAxNzE2WhgPMjEy
NjExMjAwMDE3MTZaMBkxFzAVBgNVBAMMDlBpY2tldCB0ZXN0IENBMFkwEwYHKoZI
zj0CAQYIKoZIzj0DAQcDQgAEk7T/nqBJMtdI/pZNvc8Ogcq8bVOa7mAGO5F4EuWx
KWXMs5jfZlKs3YtBpl0gGz9SLXn1Y1mtRoi0jEnaXkMdtaNjMGEwHQYDVR0OBBYE
FD6h8OII/ZBQIlLeOWGwCE0CUzi9MB8GA1UdIwQYMBaAFD6h8OII/ZBQIlLeOWGw
CE0CUzi9MA8GA1UdEwEB/wQFMAMBAf8wDgYDVR0PAQH/BAQDAgIEMAoGCCqGSM49
BAMCA0gAMEUCIQC4us6kBXgJYBDFbE1AgYBWrNayeTGmC+jT0gMwZzI0NwIgGS8m
GxYhfoEuSY+eGjn3GATAyG9nAppDhAr4f13Kn4s=
-----END CERTIFICATE-----
";
const LEAF_PEM: &str = "-----BEGIN CERTIFICATE-----
MIIBsjCCAVmgAwIBAgIULVLGX4bt34tbZSHnobaO+dukKggwCgYIKoZIzj0EAwIw
GTEXMBUGA1UEAwwOUGlja2V0IHRlc3QgQ0EwIBcNMjYxMjE0MDAxNzE2WhgPMjEy
NjExMjAwMDE3MTZaMBQxEjAQBgNVBAMMCWxvY2FsaG9zdDBZMBMGByqGSM49AgEG
CCqGSM49AwEHA0IABOQv5qqAJjaTLPLWUFvNvyg7YpvD9YwJlxRxhy0PpxHI0xKH
P9nzyIPbVToJS9r2vmOmqJIKXJEgMAsmKoGvi66jgYEwfzAaBgNVHREEEzARggls
b2NhbGhvc3SHBH8AAAEwDAYDVR0TAQH/BAIwADATBgNVHSUEDDAKBggrBgEFBQcD
ATAdBgNVHQ4EFgQU9T3awaFKTvYcXO80UHWFDuQACg0wHwYDVR0jBBgwFoAUPqHw
4gj9kFAiUt45YbAITQJTOL0wCgYIKoZIzj0EAwIDRwAwRAIgS5psibdXrjTtmPB9
Pv6zFmmVD+GX030abpjj5nuHq/sCICrK33HOfisQiF9HbTpJdt2N9zbEW2CTdw/s
tJXbHS83
-----END CERTIFICATE-----
";
const LEAF_KEY: &str = "-----BEGIN PRIVATE KEY-----
MIGHAgEAMBMGByqGSM49AgEGCCqGSM49AwEHBG0wawIBAQQgozRnxF4Di8nelaVu
O+skH2bqxs+iOYr2rSQvFJPs6VqhRANCAATkL+aqgCY2kyzy1lBbzb8oO2Kbw/WM
CZcUcYctD6cRyNMShz/Z88iD21U6CUva9r5jpqiSClyRIDALJiqBr4uu
-----END PRIVATE KEY-----
";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_calls_without_or_with_a_wrong_token_are_unauthenticated() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    let mut a = svc.admin().await;
    let none = a
        .list_versions(tonic::Request::new(admin::ListVersionsRequest {}))
        .await
        .unwrap_err();
    assert_eq!(none.code(), Code::Unauthenticated);
    for wrong in [
        "Bearer not-the-admin-token-at-all",
        "Bearer test-admin-token-012345678",
        "Basic dGVzdC1hZG1pbi10b2tlbi0wMTIzNDU2Nzg5",
        "test-admin-token-0123456789",
    ] {
        let mut r = tonic::Request::new(admin::SetOverrideRequest {
            target: Some(admin::set_override_request::Target::All(true)),
            action: admin::OverrideAction::Hold as i32,
            reason: String::new(),
        });
        r.metadata_mut()
            .insert("authorization", wrong.parse().unwrap());
        let err = a.set_override(r).await.unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated, "{wrong}");
    }
    // Nothing was changed by the refused calls.
    assert_eq!(svc.app.override_for("any"), None);
    // A streaming call is refused before its stream is read.
    let err = a
        .load_weights(tonic::Request::new(tokio_stream::iter(Vec::<
            admin::LoadWeightsRequest,
        >::new())))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    // The right token works.
    let ok = a
        .list_versions(admin_request(admin::ListVersionsRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ok.versions.len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_listener_serves_only_its_own_api() {
    let svc = start_with_admin(ServiceConfig::default()).await;
    // The Act listener does not serve PolicyAdmin, even with the token.
    let mut on_act = PolicyAdminClient::connect(format!("http://{}", svc.addr))
        .await
        .unwrap();
    let err = on_act
        .list_versions(admin_request(admin::ListVersionsRequest {}))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unimplemented, "{err:?}");
    // The admin listener does not serve PolicyService.
    let admin_addr = svc.admin_addr.unwrap();
    let mut on_admin = PolicyServiceClient::connect(format!("http://{admin_addr}"))
        .await
        .unwrap();
    let t = &sim_ticks("x", "e", 1, 1)[0];
    let err = on_admin.act(admin_request(request(t))).await.unwrap_err();
    assert_eq!(err.code(), Code::Unimplemented, "{err:?}");
    // A service without an admin token has no admin listener at all.
    let plain = start(ServiceConfig::default()).await;
    assert!(plain.admin_addr.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_listeners_speak_tls_when_configured() {
    let tmp = TempDir::new("tls");
    std::fs::write(tmp.join("tls.crt"), LEAF_PEM).unwrap();
    std::fs::write(tmp.join("tls.key"), LEAF_KEY).unwrap();
    let svc = start_with_admin(ServiceConfig {
        tls_cert: Some(tmp.join("tls.crt")),
        tls_key: Some(tmp.join("tls.key")),
        ..ServiceConfig::default()
    })
    .await;
    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(CA_PEM))
        .domain_name("localhost");
    let channel = |port: u16| {
        Endpoint::from_shared(format!("https://localhost:{port}"))
            .unwrap()
            .tls_config(tls.clone())
            .unwrap()
    };
    let mut c = PolicyServiceClient::new(channel(svc.addr.port()).connect().await.unwrap());
    let t = &sim_ticks("tls", "e", 1, 1)[0];
    let r = c.act(request(t)).await.unwrap().into_inner();
    assert_eq!(r.model_version, tests::default_version());
    // The admin listener uses the same pair (no admin pair configured).
    let mut a = PolicyAdminClient::new(
        channel(svc.admin_addr.unwrap().port())
            .connect()
            .await
            .unwrap(),
    );
    a.list_versions(admin_request(admin::ListVersionsRequest {}))
        .await
        .unwrap();
    // Plaintext to a TLS listener gets nowhere.
    let mut plain = PolicyServiceClient::new(
        Endpoint::from_shared(format!("http://{}", svc.addr))
            .unwrap()
            .timeout(Duration::from_secs(5))
            .connect_lazy(),
    );
    assert!(plain.act(request(t)).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn admin_messages_and_uploads_are_bounded() {
    let svc = start_with_admin(ServiceConfig {
        admin_max_message_bytes: 64 * 1024,
        max_upload_bytes: 256 * 1024,
        ..ServiceConfig::default()
    })
    .await;
    let tmp = TempDir::new("bounded");
    let dir = tmp.join("v2");
    write_checkpoint(&dir, "v2", 2);
    let mut a = svc.admin().await;
    // One chunk larger than the message limit.
    let big = tests::checkpoint_upload(&dir, 1 << 20);
    let err = a
        .load_weights(admin_request(tokio_stream::iter(big)))
        .await
        .unwrap_err();
    assert!(
        matches!(err.code(), Code::OutOfRange | Code::ResourceExhausted),
        "{err:?}"
    );
    // Chunks within the message limit whose total exceeds the upload bound.
    let small = tests::checkpoint_upload(&dir, 32 * 1024);
    let err = a
        .load_weights(admin_request(tokio_stream::iter(small)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert_eq!(svc.app.version(), tests::default_version());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_on_a_connection_answers_resource_exhausted() {
    // Two calls in flight per connection at most; a long batch window keeps
    // the first ones in flight while more arrive on the same connection.
    let svc = start(ServiceConfig {
        max_in_flight_per_connection: 2,
        batch_window_us: 1_000_000,
        budget_ms: 5_000,
        ..ServiceConfig::default()
    })
    .await;
    let c = svc.client().await;
    let mut calls = Vec::new();
    for s in 0..12 {
        let mut c = c.clone();
        calls.push(tokio::spawn(async move {
            let t = &sim_ticks(&format!("o{s}"), "e", 1, s)[0];
            c.act(request(t)).await.map(|r| r.into_inner().mode)
        }));
    }
    let mut shed = 0;
    let mut answered = 0;
    for h in calls {
        match h.await.unwrap() {
            Ok(_) => answered += 1,
            Err(e) => {
                assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
                shed += 1;
            }
        }
    }
    assert!(shed > 0, "nothing was shed");
    assert!(answered >= 2, "answered {answered}");
}
