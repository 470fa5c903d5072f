//! What each route needs: the least role, whether a request is audited, and
//! which path parameter names a tenant-owned resource.
//!
//! One table, keyed by method and route template, so the tests can check it
//! covers every operation of the OpenAPI document. A route missing from the
//! table needs `admin` (fail closed).

use super::Role;
use axum::http::Method;

/// The resource a path's `{id}` names, whose tenant the guard checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Owned {
    /// A study (or a pending PACS import with the same id).
    Study,
    /// A job (and with it its events, artifacts and delivery).
    Job,
}

/// What one route needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rule {
    /// Least role; `None` = public (`/healthz`, `/readyz`).
    pub role: Option<Role>,
    /// Whether a served request writes an audit row (patient data, the audit
    /// trail itself). Refused requests are always audited.
    pub audited: bool,
    /// The tenant-owned resource `{id}` names.
    pub owned: Option<Owned>,
}

const fn rule(role: Role, audited: bool, owned: Option<Owned>) -> Rule {
    Rule {
        role: Some(role),
        audited,
        owned,
    }
}

use Owned::{Job, Study};
use Role::{Admin, Reader, Submitter};

/// `(method, route template, rule)` for every route.
pub const RULES: &[(&str, &str, Rule)] = &[
    (
        "GET",
        "/healthz",
        Rule {
            role: None,
            audited: false,
            owned: None,
        },
    ),
    (
        "GET",
        "/readyz",
        Rule {
            role: None,
            audited: false,
            owned: None,
        },
    ),
    ("GET", "/metrics", rule(Admin, false, None)),
    ("GET", "/v1/methods", rule(Reader, false, None)),
    ("GET", "/openapi.json", rule(Reader, false, None)),
    ("GET", "/docs", rule(Reader, false, None)),
    ("GET", "/docs/", rule(Reader, false, None)),
    ("GET", "/docs/{*rest}", rule(Reader, false, None)),
    ("POST", "/v1/studies", rule(Submitter, true, None)),
    ("GET", "/v1/studies", rule(Reader, true, None)),
    ("GET", "/v1/studies/{id}", rule(Reader, true, Some(Study))),
    (
        "DELETE",
        "/v1/studies/{id}",
        rule(Submitter, true, Some(Study)),
    ),
    (
        "GET",
        "/v1/studies/{id}/volume",
        rule(Reader, true, Some(Study)),
    ),
    ("POST", "/v1/jobs", rule(Submitter, true, None)),
    ("GET", "/v1/jobs", rule(Reader, true, None)),
    ("GET", "/v1/jobs/{id}", rule(Reader, true, Some(Job))),
    ("DELETE", "/v1/jobs/{id}", rule(Submitter, true, Some(Job))),
    (
        "POST",
        "/v1/jobs/{id}/cancel",
        rule(Submitter, true, Some(Job)),
    ),
    ("GET", "/v1/jobs/{id}/events", rule(Reader, true, Some(Job))),
    (
        "GET",
        "/v1/jobs/{id}/artifacts",
        rule(Reader, true, Some(Job)),
    ),
    (
        "GET",
        "/v1/jobs/{id}/artifacts/{name}",
        rule(Reader, true, Some(Job)),
    ),
    (
        "GET",
        "/v1/jobs/{id}/delivery",
        rule(Reader, true, Some(Job)),
    ),
    (
        "POST",
        "/v1/jobs/{id}/deliver",
        rule(Submitter, true, Some(Job)),
    ),
    ("POST", "/dicom-web/studies", rule(Submitter, true, None)),
    ("GET", "/dicom-web/studies", rule(Reader, true, None)),
    (
        "POST",
        "/dicom-web/studies/{study}",
        rule(Submitter, true, None),
    ),
    (
        "GET",
        "/dicom-web/studies/{study}/series",
        rule(Reader, true, None),
    ),
    (
        "GET",
        "/dicom-web/studies/{study}/series/{series}/instances",
        rule(Reader, true, None),
    ),
    ("GET", "/v1/audit", rule(Admin, true, None)),
    ("GET", "/v1/admin/usage", rule(Admin, false, None)),
];

/// The rule of `method` on `template` (the matched route; `None` when unmatched).
pub fn rule_for(method: &Method, template: Option<&str>) -> Rule {
    let method = if method == Method::HEAD {
        "GET"
    } else {
        method.as_str()
    };
    // the web viewer's static files (issue 22) carry no data; its API calls send the bearer
    if template.is_some_and(|t| t == "/ui" || t.starts_with("/ui/")) {
        return Rule {
            role: None,
            audited: false,
            owned: None,
        };
    }
    template
        .and_then(|t| {
            RULES
                .iter()
                .find(|(m, p, _)| *m == method && *p == t)
                .map(|(_, _, r)| *r)
        })
        // unmatched routes answer 404 to an authenticated reader; unknown ones fail closed
        .unwrap_or(if template.is_none() {
            rule(Reader, false, None)
        } else {
            rule(Admin, true, None)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_documented_operation_has_a_rule() {
        let doc = crate::service::openapi::document();
        for (path, item) in &doc.paths.paths {
            let ops = [
                ("GET", item.get.is_some()),
                ("POST", item.post.is_some()),
                ("PUT", item.put.is_some()),
                ("DELETE", item.delete.is_some()),
                ("PATCH", item.patch.is_some()),
            ];
            for (m, present) in ops {
                if present {
                    assert!(
                        RULES.iter().any(|(rm, rp, _)| *rm == m && rp == path),
                        "{m} {path} has no access rule"
                    );
                }
            }
        }
    }

    #[test]
    fn only_health_probes_are_public() {
        for (m, p, r) in RULES {
            assert_eq!(
                r.role.is_none(),
                *p == "/healthz" || *p == "/readyz",
                "{m} {p}"
            );
        }
        assert_eq!(rule_for(&Method::GET, Some("/nope")).role, Some(Admin));
        assert_eq!(
            rule_for(&Method::GET, Some("/ui/assets/{*path}")).role,
            None
        );
        assert_eq!(rule_for(&Method::GET, None).role, Some(Reader));
    }
}
