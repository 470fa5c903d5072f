//! The method registry: one serde-tagged enum naming every fine registrar
//! with its typed parameters, as accepted by the CLI, the API and job specs.
//!
//! JSON form: `{"method": "icp", "params": {"max_iterations": 30}}`; every
//! parameter is optional (documented defaults) and unknown parameters are
//! rejected, so a typo never silently falls back to a default.

use super::bcpd::Bcpd;
use super::clureg::CluReg;
use super::cpd::{CpdAffine, CpdRigid};
use super::ffd::Ffd;
use super::icp::Icp;
use super::sicp::Sicp;
use super::{Registrar, RegistrationError};
use serde::{Deserialize, Serialize};

/// A fine registration method with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", content = "params")]
pub enum Method {
    /// Point-to-point ICP (Besl & McKay 1992), optionally trimmed.
    #[serde(rename = "icp")]
    Icp(Icp),
    /// Scaled ICP with a bounded scale (Ying et al. 2009).
    #[serde(rename = "sicp")]
    Sicp(Sicp),
    /// Coherent Point Drift, rigid with optional scale (Myronenko & Song 2010).
    #[serde(rename = "cpd-rigid")]
    CpdRigid(CpdRigid),
    /// Coherent Point Drift, affine (Myronenko & Song 2010).
    #[serde(rename = "cpd-affine")]
    CpdAffine(CpdAffine),
    /// Bayesian Coherent Point Drift with BCPD++ acceleration (Hirose 2021).
    #[serde(rename = "bcpd++")]
    BcpdPlusPlus(Bcpd),
    /// Multi-level cubic B-spline free-form deformation (Rueckert et al. 1999).
    #[serde(rename = "ffd")]
    Ffd(Ffd),
    /// Correspondence-free registration by fuzzy clustering (Zhao et al. 2024).
    #[serde(rename = "clureg")]
    CluReg(CluReg),
}

impl Method {
    /// The API names of every registered method.
    pub const NAMES: &'static [&'static str] = &[
        "icp",
        "sicp",
        "cpd-rigid",
        "cpd-affine",
        "bcpd++",
        "ffd",
        "clureg",
    ];

    /// The method's API name.
    pub fn name(&self) -> &'static str {
        self.registrar().name()
    }

    /// Builds a method from its API name and optional JSON parameters
    /// (`None` = all defaults).
    ///
    /// # Errors
    /// [`RegistrationError::InvalidParameter`] naming `method` for an unknown
    /// name, or `params` with serde's message for a wrong or unknown field.
    pub fn from_name(
        name: &str,
        params: Option<serde_json::Value>,
    ) -> Result<Method, RegistrationError> {
        if !Self::NAMES.contains(&name) {
            return Err(RegistrationError::InvalidParameter {
                name: "method",
                reason: format!("unknown method {name:?}; one of {}", Self::NAMES.join(", ")),
            });
        }
        let params = params.unwrap_or_else(|| serde_json::json!({}));
        serde_json::from_value(serde_json::json!({"method": name, "params": params})).map_err(|e| {
            RegistrationError::InvalidParameter {
                name: "params",
                reason: e.to_string(),
            }
        })
    }

    /// The parameters as JSON (all fields, defaults filled in).
    pub fn params_json(&self) -> serde_json::Value {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::Object(mut map)) => {
                map.remove("params").unwrap_or(serde_json::Value::Null)
            }
            _ => serde_json::Value::Null,
        }
    }

    /// Checks the parameters' bounds without any cloud ([`Registrar::check_params`]).
    ///
    /// # Errors
    /// [`RegistrationError::InvalidParameter`] naming the field.
    pub fn check_params(&self) -> Result<(), RegistrationError> {
        self.registrar().check_params()
    }

    /// The registrar that runs this method.
    pub fn registrar(&self) -> Box<dyn Registrar> {
        match self {
            Method::Icp(p) => Box::new(p.clone()),
            Method::Sicp(p) => Box::new(p.clone()),
            Method::CpdRigid(p) => Box::new(p.clone()),
            Method::CpdAffine(p) => Box::new(p.clone()),
            Method::BcpdPlusPlus(p) => Box::new(p.clone()),
            Method::Ffd(p) => Box::new(p.clone()),
            Method::CluReg(p) => Box::new(p.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_builds_with_defaults_and_round_trips() {
        for &name in Method::NAMES {
            let m = Method::from_name(name, None).unwrap();
            assert_eq!(m.name(), name);
            let json = serde_json::to_value(&m).unwrap();
            assert_eq!(json["method"], name);
            let back: Method = serde_json::from_value(json).unwrap();
            assert_eq!(back, m);
            assert!(m.params_json().is_object());
        }
    }

    #[test]
    fn unknown_names_and_fields_are_rejected() {
        assert!(matches!(
            Method::from_name("cpd-nonrigid-typo", None),
            Err(RegistrationError::InvalidParameter { name: "method", .. })
        ));
        let err = Method::from_name("icp", Some(serde_json::json!({"max_iteration": 3})));
        assert!(matches!(
            err,
            Err(RegistrationError::InvalidParameter { name: "params", .. })
        ));
        let ok = Method::from_name("icp", Some(serde_json::json!({"max_iterations": 3}))).unwrap();
        assert_eq!(
            ok,
            Method::Icp(Icp {
                max_iterations: 3,
                ..Icp::default()
            })
        );
    }
}
