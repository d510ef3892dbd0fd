//! grpc.health.v1 statuses: the whole server and one entry per serving detector.

use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;

/// The service name of the policystop API itself.
pub const API_SERVICE: &str = "policystop.v1.PolicyStop";

/// The health service name of one detector.
pub fn detector_service(name: &str) -> String {
    format!("policystop.detector.{name}")
}

#[derive(Clone)]
pub struct Health {
    reporter: HealthReporter,
    detectors: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl Health {
    pub fn new(reporter: HealthReporter) -> Self {
        Health { reporter, detectors: Default::default() }
    }

    /// Overall status of the server ("" and the API service).
    pub async fn set_overall(&self, status: ServingStatus) {
        self.reporter.set_service_status("", status).await;
        self.reporter.set_service_status(API_SERVICE, status).await;
    }

    pub async fn set_detector_serving(&self, name: &str) {
        self.detectors.lock().unwrap_or_else(|p| p.into_inner()).push(name.to_owned());
        self.reporter.set_service_status(detector_service(name), ServingStatus::Serving).await;
    }

    /// Everything NOT_SERVING: the start of shutdown.
    pub async fn set_all_not_serving(&self) {
        self.set_overall(ServingStatus::NotServing).await;
        let names = self.detectors.lock().unwrap_or_else(|p| p.into_inner()).clone();
        for name in names {
            self.reporter.set_service_status(detector_service(&name), ServingStatus::NotServing).await;
        }
    }
}
