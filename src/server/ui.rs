//! The web playground (`docs/api.md`, "Playground"): one HTML page at `/`, our ES modules and
//! stylesheet under `/ui/`, and three.js vendored from npm (`assets/ui/vendor/`), all embedded in
//! the binary so the page works offline and in the Docker image. It calls the public `/v1/*` API
//! like any client (with the API key the user types), so it needs no route of its own.

use super::error::ApiError;
use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::sync::OnceLock;

/// How a file may be cached.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Caching {
    /// Our own files: revalidated on every use (`no-cache` with an `ETag`), so a new binary's page
    /// is seen at once.
    Revalidate,
    /// Vendored files under a versioned path: cached for a year without asking.
    Immutable,
}

/// One embedded file, by its path under `/ui/` (`""` is the page at `/`).
struct Asset {
    path: &'static str,
    content_type: &'static str,
    caching: Caching,
    body: &'static [u8],
}

const JS: &str = "text/javascript; charset=utf-8";

/// An embedded file of `assets/ui/`.
macro_rules! asset {
    ($path:expr, $file:expr, $content_type:expr, $caching:expr) => {
        Asset {
            path: $path,
            content_type: $content_type,
            caching: $caching,
            body: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/ui/", $file)),
        }
    };
}

/// A file of the vendored three.js: its npm version is in the path, so it never changes.
macro_rules! three {
    ($file:expr, $content_type:expr) => {
        asset!(
            concat!("vendor/three-0.180.0/", $file),
            concat!("vendor/three-0.180.0/", $file),
            $content_type,
            Caching::Immutable
        )
    };
}

static ASSETS: &[Asset] = &[
    asset!(
        "",
        "index.html",
        "text/html; charset=utf-8",
        Caching::Revalidate
    ),
    asset!("app.js", "app.js", JS, Caching::Revalidate),
    asset!("viewer.js", "viewer.js", JS, Caching::Revalidate),
    asset!(
        "style.css",
        "style.css",
        "text/css; charset=utf-8",
        Caching::Revalidate
    ),
    three!("build/three.module.min.js", JS),
    three!("build/three.core.min.js", JS),
    three!("examples/jsm/controls/OrbitControls.js", JS),
    three!("examples/jsm/loaders/GLTFLoader.js", JS),
    three!("examples/jsm/utils/BufferGeometryUtils.js", JS),
    three!("LICENSE", "text/plain; charset=utf-8"),
];

/// The page's security policy: only this origin's scripts, styles and API (the import map is the
/// one inline script), no framing.
const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self' 'unsafe-inline'; \
     style-src 'self'; img-src 'self' data: blob:; connect-src 'self' data: blob:; \
     object-src 'none'; base-uri 'none'; frame-ancestors 'none'";

/// The paths served under `/ui/`.
pub fn asset_paths() -> impl Iterator<Item = &'static str> {
    ASSETS.iter().map(|a| a.path).filter(|p| !p.is_empty())
}

/// `GET /`: the playground page.
pub async fn index(headers: HeaderMap) -> Response {
    serve_asset("", &headers)
}

/// `GET /ui/{*path}`: one of the page's files, or the JSON 404 of any unknown route.
pub async fn asset(Path(path): Path<String>, headers: HeaderMap) -> Response {
    serve_asset(&path, &headers)
}

fn serve_asset(path: &str, request: &HeaderMap) -> Response {
    let Some((index, asset)) = ASSETS.iter().enumerate().find(|(_, a)| a.path == path) else {
        return ApiError::not_found("no such route").into_response();
    };
    // the gzip copy when the client takes it (three.js: 888 KB as sent, about 230 KB gzipped)
    let gzip = accepts_gzip(request).then(|| gzipped(index)).flatten();
    let etag = match gzip {
        Some(_) => gzip_etag(index),
        None => etag(index),
    };
    let mut response = if if_none_match(request, etag) {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        let mut ok = match gzip {
            Some(body) => {
                let mut r = body.into_response();
                r.headers_mut()
                    .insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
                r
            }
            None => asset.body.into_response(),
        };
        ok.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(asset.content_type),
        );
        ok
    };
    let headers = response.headers_mut();
    headers.insert(header::ETAG, etag.clone());
    headers.insert(header::VARY, HeaderValue::from_static("accept-encoding"));
    headers.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static(match asset.caching {
            Caching::Revalidate => "no-cache",
            Caching::Immutable => "public, max-age=31536000, immutable",
        }),
    );
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    if asset.path.is_empty() {
        headers.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CONTENT_SECURITY_POLICY),
        );
    }
    response
}

/// Whether the client's `If-None-Match` names `etag` (or is `*`).
fn if_none_match(request: &HeaderMap, etag: &HeaderValue) -> bool {
    let Some(tags) = request
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let ours = etag.to_str().unwrap_or_default();
    tags.split(',')
        .map(|t| t.trim().trim_start_matches("W/"))
        .any(|t| t == "*" || t == ours)
}

/// Whether `Accept-Encoding` takes gzip (named, or `*`, with a q-value above 0).
fn accepts_gzip(request: &HeaderMap) -> bool {
    let Some(value) = request
        .get(header::ACCEPT_ENCODING)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    value.split(',').any(|item| {
        let mut parts = item.split(';');
        let coding = parts.next().unwrap_or_default().trim();
        let q = parts
            .filter_map(|p| p.trim().strip_prefix("q="))
            .find_map(|q| q.trim().parse::<f32>().ok())
            .unwrap_or(1.0);
        (coding.eq_ignore_ascii_case("gzip") || coding == "*") && q > 0.0
    })
}

/// Asset `index` gzipped, compressed once on first use; `None` when gzip does not make it
/// smaller (or failed, which cannot happen writing to memory).
fn gzipped(index: usize) -> Option<&'static [u8]> {
    static GZ: OnceLock<Vec<OnceLock<Option<Vec<u8>>>>> = OnceLock::new();
    let cells = GZ.get_or_init(|| ASSETS.iter().map(|_| OnceLock::new()).collect());
    cells
        .get(index)?
        .get_or_init(|| {
            let body = ASSETS.get(index)?.body;
            let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
            std::io::Write::write_all(&mut enc, body).ok()?;
            let out = enc.finish().ok()?;
            (out.len() < body.len()).then_some(out)
        })
        .as_deref()
}

/// The `ETag` of asset `index`'s gzip copy: its identity tag with `-gz`, so a cache that holds
/// one encoding never revalidates it as the other.
fn gzip_etag(index: usize) -> &'static HeaderValue {
    static TAGS: OnceLock<Vec<HeaderValue>> = OnceLock::new();
    let tags = TAGS.get_or_init(|| {
        (0..ASSETS.len())
            .map(|i| {
                let plain = etag(i).to_str().unwrap_or("\"0\"").trim_matches('"');
                HeaderValue::from_str(&format!("\"{plain}-gz\""))
                    .unwrap_or(HeaderValue::from_static("\"0-gz\""))
            })
            .collect()
    });
    &tags[index]
}

/// The strong `ETag` of asset `index`: the first 128 bits of its SHA-256, computed once.
fn etag(index: usize) -> &'static HeaderValue {
    static TAGS: OnceLock<Vec<HeaderValue>> = OnceLock::new();
    let tags = TAGS.get_or_init(|| {
        ASSETS
            .iter()
            .map(|a| {
                let digest = Sha256::digest(a.body);
                let hex: String = digest[..16].iter().map(|b| format!("{b:02x}")).collect();
                HeaderValue::from_str(&format!("\"{hex}\""))
                    .unwrap_or(HeaderValue::from_static("\"0\""))
            })
            .collect()
    });
    &tags[index]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vendored three.js folder (its npm version is in the name, so its files never change).
    const THREE_DIR: &str = "vendor/three-0.180.0";

    #[test]
    fn every_vendored_asset_is_under_the_versioned_folder_and_immutable() {
        for asset in ASSETS {
            let vendored = asset.path.starts_with("vendor/");
            assert_eq!(
                vendored,
                asset.caching == Caching::Immutable,
                "{}",
                asset.path
            );
            if vendored {
                assert!(asset.path.starts_with(THREE_DIR), "{}", asset.path);
            }
        }
    }

    #[test]
    fn gzip_is_taken_only_when_accepted_and_round_trips() {
        let with = |v: &'static str| {
            let mut h = HeaderMap::new();
            h.insert(header::ACCEPT_ENCODING, HeaderValue::from_static(v));
            accepts_gzip(&h)
        };
        assert!(with("gzip, deflate, br"));
        assert!(with("br;q=1.0, GZIP;q=0.5"));
        assert!(with("*"));
        assert!(!with("gzip;q=0"));
        assert!(!with("br, deflate"));
        assert!(!accepts_gzip(&HeaderMap::new()));
        let three = ASSETS
            .iter()
            .position(|a| a.path.ends_with("three.core.min.js"))
            .unwrap();
        let gz = gzipped(three).unwrap();
        assert!(
            gz.len() * 3 < ASSETS[three].body.len(),
            "{} bytes",
            gz.len()
        );
        let mut back = Vec::new();
        std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(gz), &mut back).unwrap();
        assert_eq!(back, ASSETS[three].body);
        assert_ne!(gzip_etag(three), etag(three));
    }

    #[test]
    fn if_none_match_accepts_lists_weak_tags_and_star() {
        let etag = HeaderValue::from_static("\"abc\"");
        let with = |v: &'static str| {
            let mut h = HeaderMap::new();
            h.insert(header::IF_NONE_MATCH, HeaderValue::from_static(v));
            if_none_match(&h, &etag)
        };
        assert!(with("\"abc\""));
        assert!(with("\"x\", W/\"abc\""));
        assert!(with("*"));
        assert!(!with("\"abd\""));
        assert!(!if_none_match(&HeaderMap::new(), &etag));
    }
}
