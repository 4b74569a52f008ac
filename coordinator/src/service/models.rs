//! The model service: artifacts (models, datasets) up and down.

use tonic::{Request, Response, Status};
use twintune_proto::pb::model_service_server::ModelService;
use twintune_proto::{ServiceError, pb};
use twintune_store::{ArtifactInfo, ArtifactKind, Store};

use super::{Handle, store_unavailable};
use crate::core::now_ms;

fn kind_of(k: i32) -> Result<ArtifactKind, Status> {
    let k = pb::ArtifactKind::try_from(k)
        .map_err(|_| ServiceError::invalid("kind", format!("unknown kind {k}")))?;
    Ok(ArtifactKind::try_from(k).map_err(ServiceError::from)?)
}

#[tonic::async_trait]
impl<S: Store + Clone> ModelService for Handle<S> {
    async fn upload(
        &self,
        req: Request<pb::UploadArtifactRequest>,
    ) -> Result<Response<pb::ArtifactInfo>, Status> {
        let r = req.into_inner();
        let kind = kind_of(r.kind)?;
        if r.id.is_empty()
            || !r
                .id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(
                ServiceError::invalid("id", format!("{:?} is not a content id", r.id)).into(),
            );
        }
        if r.data.is_empty() {
            return Err(ServiceError::invalid("data", "empty artifact").into());
        }
        let info = ArtifactInfo {
            kind,
            id: r.id,
            size: r.data.len() as u64,
            name: r.name,
            created_unix_ms: now_ms(),
            labels: r.labels.into_iter().collect(),
        };
        self.c()?
            .store
            .put_artifact(&info, &r.data)
            .await
            .map_err(store_unavailable)?;
        Ok(Response::new((&info).into()))
    }

    async fn download(
        &self,
        req: Request<pb::DownloadArtifactRequest>,
    ) -> Result<Response<pb::Artifact>, Status> {
        let r = req.into_inner();
        let kind = kind_of(r.kind)?;
        let (info, data) = self
            .c()?
            .store
            .artifact(kind, &r.id)
            .await
            .map_err(store_unavailable)?
            .ok_or(ServiceError::NotFound {
                what: kind.as_str(),
                id: r.id,
            })?;
        Ok(Response::new(pb::Artifact {
            info: Some((&info).into()),
            data,
        }))
    }

    async fn list(
        &self,
        req: Request<pb::ListArtifactsRequest>,
    ) -> Result<Response<pb::ListArtifactsResponse>, Status> {
        let kind = kind_of(req.into_inner().kind)?;
        let all = self
            .c()?
            .store
            .artifacts(kind)
            .await
            .map_err(store_unavailable)?;
        Ok(Response::new(pb::ListArtifactsResponse {
            artifacts: all.iter().map(pb::ArtifactInfo::from).collect(),
        }))
    }
}
