//! The real `clarity-server` binary on 127.0.0.1 with an ephemeral port answers /healthz and serves
//! the dashboard page.

mod http_support;

use http_support::Server;
use reqwest::Version;

#[test]
fn server_binary_answers_health_and_serves_the_dashboard() {
    let server = Server::start(&[]);
    let health = server.get_raw("/healthz");
    let status = (health.version(), health.status().as_u16());
    let health = health.text().expect("the health answer");
    assert_eq!(status, (Version::HTTP_11, 200), "{health}");
    assert!(health.contains(r#""status":"ok""#), "{health}");
    let index = server.get_raw("/");
    let status = (index.version(), index.status().as_u16());
    let index = index.text().expect("the page");
    assert!(
        status == (Version::HTTP_11, 200) && index.contains("Clarity"),
        "{status:?} {index}"
    );
    let nope = server.get_raw("/nope");
    assert_eq!(
        (nope.version(), nope.status().as_u16()),
        (Version::HTTP_11, 404)
    );
}
