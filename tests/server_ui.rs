//! The web playground over real HTTP: `/` and every file it loads (found from the page's own
//! references and each module's relative imports, so a missing or renamed file fails here), their
//! content types and cache headers, `If-None-Match`, the JSON 404 when the playground is off or a
//! file is unknown, and the API key that guards `/v1/*` but not the page.

mod common;

use common::{Req, TestGenerator, TestServer, assert_error, config};
use fc4dfs::server::ServerConfig;
use reqwest::Url;
use std::collections::{BTreeSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

async fn server_with(config: ServerConfig) -> TestServer {
    TestServer::start(config, Arc::new(TestGenerator::new(Duration::ZERO))).await
}

/// The quoted strings of `text` that follow `marker` (e.g. `src="`), up to the closing quote.
fn quoted_after(text: &str, marker: &str, quote: char) -> Vec<String> {
    text.match_indices(marker)
        .filter_map(|(at, _)| {
            let rest = &text[at + marker.len()..];
            rest.find(quote).map(|end| rest[..end].to_string())
        })
        .collect()
}

/// The page's import map: specifier (or prefix ending in `/`) to page-relative URL.
type ImportMap = Vec<(String, String)>;

/// What the page loads (its `href`/`src` files under `ui/`) and its import map.
fn page_references(html: &str) -> (Vec<String>, ImportMap) {
    let refs: Vec<String> = ["href=\"", "src=\""]
        .iter()
        .flat_map(|m| quoted_after(html, m, '"'))
        .filter(|r| r.starts_with("ui/") || r.starts_with("./ui/"))
        .collect();
    let open = "<script type=\"importmap\">";
    let map_start = html.find(open).expect("an import map") + open.len();
    let map_end = map_start + html[map_start..].find("</script>").expect("its end");
    let map: serde_json::Value =
        serde_json::from_str(&html[map_start..map_end]).expect("the import map is JSON");
    let imports = map["imports"]
        .as_object()
        .expect("imports")
        .iter()
        .map(|(name, target)| (name.clone(), target.as_str().expect("a URL").to_string()))
        .collect();
    (refs, imports)
}

/// The module specifiers a JS file imports (`from './x.js'`, minified `from"./x.js"`).
fn imports_of(js: &str) -> Vec<String> {
    ["from '", "from \"", "from\"", "import '", "import \""]
        .iter()
        .flat_map(|m| quoted_after(js, m, m.chars().last().unwrap_or('"')))
        .collect()
}

/// Where the browser fetches `specifier` imported by the module at `from`: relative to it, or
/// through the import map (relative to the page); `None` for other specifiers (URLs in comments).
fn resolve(specifier: &str, from: &Url, page: &Url, map: &ImportMap) -> Option<Url> {
    if specifier.starts_with("./") || specifier.starts_with("../") {
        return from.join(specifier).ok();
    }
    map.iter().find_map(|(name, target)| {
        if name == specifier {
            page.join(target).ok()
        } else if let Some(rest) = specifier
            .strip_prefix(name.as_str())
            .filter(|_| name.ends_with('/'))
        {
            page.join(&format!("{target}{rest}")).ok()
        } else {
            None
        }
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_and_every_file_it_loads_are_served_with_types_and_cache_headers() {
    let server = server_with(config()).await;
    let page = server.get("/").await;
    assert_eq!(page.status(), 200);
    assert_eq!(page.headers()["content-type"], "text/html; charset=utf-8");
    assert_eq!(page.headers()["cache-control"], "no-cache");
    assert_eq!(page.headers()["x-content-type-options"], "nosniff");
    let csp = page.headers()["content-security-policy"].to_str().unwrap();
    assert!(
        csp.contains("default-src 'self'") && csp.contains("frame-ancestors 'none'"),
        "{csp}"
    );
    let html = page.text().await.unwrap();
    assert!(html.contains("<canvas id=\"view\""));

    let base = Url::parse(&server.url("/")).unwrap();
    let (refs, map) = page_references(&html);
    let mut queue: VecDeque<Url> = refs
        .iter()
        .chain(
            map.iter()
                .filter(|(n, _)| !n.ends_with('/'))
                .map(|(_, t)| t),
        )
        .map(|r| base.join(r).unwrap())
        .collect();
    assert!(queue.len() >= 4, "style, app, three and the licence link");
    let mut seen = BTreeSet::new();
    while let Some(url) = queue.pop_front() {
        if !seen.insert(url.path().to_string()) {
            continue;
        }
        let response = server.get(url.path()).await;
        assert_eq!(response.status(), 200, "{url}");
        let headers = response.headers().clone();
        let content_type = headers["content-type"].to_str().unwrap();
        let expected = match url.path().rsplit('.').next() {
            Some("js") => "text/javascript; charset=utf-8",
            Some("css") => "text/css; charset=utf-8",
            _ => "text/plain; charset=utf-8",
        };
        assert_eq!(content_type, expected, "{url}");
        let vendored = url.path().starts_with("/ui/vendor/three-");
        let cache = headers["cache-control"].to_str().unwrap();
        if vendored {
            assert_eq!(cache, "public, max-age=31536000, immutable", "{url}");
        } else {
            assert_eq!(cache, "no-cache", "{url}");
        }
        assert!(headers.contains_key("etag"), "{url}");
        let body = response.text().await.unwrap();
        assert!(!body.is_empty(), "{url}");
        if expected.starts_with("text/javascript") {
            queue.extend(
                imports_of(&body)
                    .iter()
                    .filter_map(|i| resolve(i, &url, &base, &map)),
            );
        }
    }
    for needed in [
        "/ui/app.js",
        "/ui/viewer.js",
        "/ui/style.css",
        "/ui/vendor/three-0.180.0/build/three.module.min.js",
        "/ui/vendor/three-0.180.0/build/three.core.min.js",
        "/ui/vendor/three-0.180.0/examples/jsm/loaders/GLTFLoader.js",
        "/ui/vendor/three-0.180.0/examples/jsm/controls/OrbitControls.js",
        "/ui/vendor/three-0.180.0/examples/jsm/utils/BufferGeometryUtils.js",
        "/ui/vendor/three-0.180.0/LICENSE",
    ] {
        assert!(
            seen.contains(needed),
            "{needed} not reached from the page: {seen:?}"
        );
    }
    let served: BTreeSet<String> = fc4dfs::server::ui::asset_paths()
        .map(|p| format!("/ui/{p}"))
        .collect();
    assert_eq!(served, seen, "every embedded file is used by the page");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn files_go_gzipped_to_a_client_that_accepts_gzip_with_their_own_etag() {
    let server = server_with(config()).await;
    let mut sent = 0;
    let mut raw = 0;
    for path in [
        "/",
        "/ui/app.js",
        "/ui/vendor/three-0.180.0/build/three.core.min.js",
    ] {
        let plain = server.get(path).await;
        assert!(plain.headers().get("content-encoding").is_none(), "{path}");
        assert_eq!(plain.headers()["vary"], "accept-encoding");
        let plain_tag = plain.headers()["etag"].to_str().unwrap().to_string();
        let plain_body = plain.bytes().await.unwrap();
        let gz = server
            .send(Req::get(path).header("accept-encoding", "br, gzip;q=0.8"))
            .await;
        assert_eq!(gz.status(), 200, "{path}");
        assert_eq!(gz.headers()["content-encoding"], "gzip", "{path}");
        assert_eq!(gz.headers()["vary"], "accept-encoding");
        let gz_tag = gz.headers()["etag"].to_str().unwrap().to_string();
        assert_ne!(gz_tag, plain_tag, "{path}: one tag per encoding");
        let body = gz.bytes().await.unwrap();
        let mut back = Vec::new();
        std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&body[..]), &mut back)
            .unwrap();
        assert_eq!(back, plain_body, "{path}: the gzip copy is the file");
        sent += body.len();
        raw += plain_body.len();
        let again = server
            .send(
                Req::get(path)
                    .header("accept-encoding", "gzip")
                    .header("if-none-match", &gz_tag),
            )
            .await;
        assert_eq!(again.status(), 304, "{path}");
        let other = server
            .send(Req::get(path).header("if-none-match", &gz_tag))
            .await;
        assert_eq!(
            other.status(),
            200,
            "{path}: the gzip tag does not match the plain file"
        );
    }
    assert!(sent * 3 < raw, "gzip sent {sent} of {raw} bytes");
    let refused = server
        .send(Req::get("/ui/app.js").header("accept-encoding", "gzip;q=0"))
        .await;
    assert!(refused.headers().get("content-encoding").is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_matching_etag_is_304_without_a_body_and_unknown_files_are_json_404() {
    let server = server_with(config()).await;
    for path in ["/", "/ui/app.js"] {
        let first = server.get(path).await;
        let etag = first.headers()["etag"].to_str().unwrap().to_string();
        assert!(etag.starts_with('"') && etag.len() == 34, "{etag}");
        let again = server
            .send(Req::get(path).header("if-none-match", &format!("W/\"x\", {etag}")))
            .await;
        assert_eq!(again.status(), 304, "{path}");
        assert_eq!(again.headers()["etag"].to_str().unwrap(), etag);
        assert!(again.bytes().await.unwrap().is_empty());
        let stale = server
            .send(Req::get(path).header("if-none-match", "\"0123\""))
            .await;
        assert_eq!(stale.status(), 200, "{path}");
    }
    for unknown in [
        "/ui/",
        "/ui/nope.js",
        "/ui/vendor/three-0.180.0/build/three.cjs",
        "/index.html",
    ] {
        assert_error(server.get(unknown).await, 404, "not_found", None).await;
    }
    let post = server.send(Req::post("/").body("x")).await;
    assert_error(post, 405, "bad_request", None).await;

    let text = server.get_text("/metrics").await;
    assert!(
        text.contains(r#"route="/ui/*",method="GET",status="200""#),
        "the page's files share one route label: {text}"
    );
    assert!(text.contains(r#"route="/",method="GET",status="304""#));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_the_ui_off_its_paths_are_unknown_routes() {
    let server = server_with(ServerConfig {
        ui: false,
        ..config()
    })
    .await;
    for path in [
        "/",
        "/ui/app.js",
        "/ui/vendor/three-0.180.0/build/three.module.min.js",
    ] {
        assert_error(server.get(path).await, 404, "not_found", None).await;
    }
    assert_eq!(server.get("/v1/model").await.status(), 200);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_key_guards_v1_but_not_the_page() {
    let server = server_with(ServerConfig {
        api_key: Some("ui-key-123".into()),
        ..config()
    })
    .await;
    for path in ["/", "/ui/app.js", "/ui/vendor/three-0.180.0/LICENSE"] {
        assert_eq!(server.get(path).await.status(), 200, "{path} needs no key");
    }
    assert_error(server.get("/v1/model").await, 401, "unauthorized", None).await;
    let keyed = server
        .send(Req::get("/v1/model").bearer("ui-key-123"))
        .await;
    assert_eq!(keyed.status(), 200);
    let app = server.get_text("/ui/app.js").await;
    assert!(
        app.contains("Authorization = `Bearer ${key}`"),
        "the page sends the key it is given as a bearer token"
    );
}
